"""What ``hybridfluid render`` is asked for: the camera, the options that decide a frame's
pixels, the ``--frames`` range, and the checks of each (:class:`RenderError` names the
option)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .run_folder import RunInfo

PROG = "hybridfluid render"

#: Colour modes, as the viewer's (``protocol.COLOUR_MODES``); the viewer starts with speed.
COLOR_MODES = ("speed", "density", "pressure", "plain")
DEFAULT_COLOR = "speed"  # app.js: state.colourBy = 'speed'
#: The viewer's looks (``FluidView.looks``, render.js): a water surface (screen-space fluid
#: rendering, surface.js) or the particles as beads coloured by ``color_by``.
LOOKS = ("surface", "particles")
#: A movie is drawn offline, so the surface is the default even on software WebGL, where the
#: live viewer starts with particles: in SwiftShader at 1280x800 a surface frame took 306 ms
#: against the particles' 67 at 20k particles, 295 against 235 at 50k (bench_look.py, the
#: dam break's column, load 6-10 on 2 cores, the targets at half resolution); the whole
#: command (full-resolution targets, PNG and H.264 included) 1.28 frames/s against 2.93 for
#: 16 frames of a 20k dam break at 1280x720 (load 7).
DEFAULT_LOOK = "surface"
DEFAULT_WIDTH, DEFAULT_HEIGHT = 1280, 720
MIN_SIZE, MAX_SIZE = 16, 8192  # px; Chromium's viewport and textures stay well within
DEFAULT_FPS = 30.0  # a movie's rate when the run recorded none (hybridfluid run --fps 0)


class RenderError(ValueError):
    """A mistake in the command line or its inputs; the message names the option."""


@dataclass(frozen=True)
class Camera:
    """Where the picture is seen from; None keeps the viewer's default framing for that part
    (``FluidView.frame``: the whole box, seen from the front, above and to the right).

    Attributes:
        eye: camera position, m (world coordinates, y up).
        target: the point at the picture's centre, m.
        fov: vertical field of view, degrees (the viewer's is 40).
    """

    eye: tuple[float, float, float] | None = None
    target: tuple[float, float, float] | None = None
    fov: float | None = None


@dataclass(frozen=True)
class RenderOptions:
    """Everything that decides the pixels of a frame (recorded beside the stills).

    Attributes:
        width, height: picture size, px.
        look: one of :data:`LOOKS`; the surface is coloured by the water's thickness, not by
            ``color_by``.
        color_by: colour mode, one of :data:`COLOR_MODES` (the particles' look).
        color_range: the values mapped to the colour map's ends (the field's unit: m/s,
            kg/m^3, Pa); None: from the run (see the module docstring).
        camera: the camera as requested.
    """

    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    look: str = DEFAULT_LOOK
    color_by: str = DEFAULT_COLOR
    color_range: tuple[float, float] | None = None
    camera: Camera = Camera()


DEFAULT_OPTIONS = RenderOptions()
"""The viewer's framing, the water surface, at 1280x720: what
:func:`~hybridfluid.render.render` draws unasked."""


def parse_frames(text: str | None, count: int) -> range:
    """``--frames``: ``START:STOP:STEP`` (STOP exclusive, each part optional) or one frame
    number, over the positions 0..count-1 of the run's frames."""
    if text is None:
        return range(count)
    allowed = (
        f"expected FRAME (0 to {count - 1}) or START:STOP[:STEP] with 0 <= START < STOP <= "
        f"{count} (STOP exclusive: the run has {count} frame(s)), e.g. 0:{count}:2"
    )
    parts = text.split(":")
    if len(parts) > 3 or (len(parts) == 1 and not parts[0].strip()):
        raise RenderError(f"--frames {text!r}: {allowed}")
    try:
        values = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise RenderError(f"--frames {text!r}: {allowed}") from None
    if len(values) == 1:
        start, stop, step = values[0], values[0] + 1, 1  # type: ignore[operator]
    else:
        start, stop = values[0], values[1]
        step = values[2] if len(values) == 3 else None
        start = 0 if start is None else start
        stop = count if stop is None else stop
        step = 1 if step is None else step
    if step < 1:
        raise RenderError(f"--frames {text!r}: the step must be 1 or more")
    if not 0 <= start < count or not start < stop <= count:
        raise RenderError(f"--frames {text!r}: out of bounds; {allowed}")
    return range(start, stop, step)


def _numbers(text: str, count: int) -> tuple[float, ...] | None:
    """``count`` finite numbers, comma-separated; None when ``text`` is not that."""
    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        return None
    return values if len(values) == count and all(map(math.isfinite, values)) else None


def parse_vector(text: str, option: str) -> tuple[float, float, float]:
    """``X,Y,Z`` -> three finite floats."""
    values = _numbers(text, 3)
    if values is None:
        raise RenderError(
            f"{option} {text!r}: expected X,Y,Z (three numbers in metres, world coordinates "
            "with y up), e.g. 2.0,1.5,3.0"
        )
    return values  # type: ignore[return-value]


def parse_range(text: str) -> tuple[float, float]:
    """``--color-range LO,HI`` -> two finite floats (LO < HI is checked with the options)."""
    values = _numbers(text, 2)
    if values is None:
        raise RenderError(f"--color-range {text!r}: expected LO,HI (two numbers, LO < HI)")
    return values  # type: ignore[return-value]


def check_camera(camera: Camera, run: RunInfo) -> None:
    """Refuse a camera that cannot give a picture: eye on the target, a vertical view (the
    picture's up is +y, as in the viewer), a field of view out of range."""
    if camera.fov is not None and not 1.0 <= camera.fov <= 170.0:
        raise RenderError(
            f"--fov {camera.fov:g}: expected a vertical field of view from 1 to 170 degrees "
            "(the viewer's is 40)"
        )
    if camera.eye is None:
        return
    target = np.array(camera.target) if camera.target is not None else run.centre
    view = target - np.array(camera.eye)
    length = float(np.linalg.norm(view))
    where = "--camera-target" if camera.target is not None else "the box's centre"
    if length < 1e-9:
        raise RenderError(
            f"--camera-eye {xyz(camera.eye)}: the eye is on the target ({where}); move it away"
        )
    if math.hypot(view[0], view[2]) < 1e-3 * length:
        raise RenderError(
            f"--camera-eye {xyz(camera.eye)}: looking straight down or up at {where}; the "
            "picture's up is +y, so the view needs some horizontal offset (e.g. move the eye "
            "a little along z)"
        )


def xyz(v: Sequence[float]) -> str:
    """A vector as the command line writes it: ``X,Y,Z``."""
    return ",".join(f"{c:g}" for c in v)
