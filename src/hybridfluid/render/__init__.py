"""``hybridfluid render``: a run folder's frames as PNG stills or an MP4, with the viewer's look.

There is no second renderer: the frames are drawn by the live viewer's own ``FluidView``
(``viewer/static/render.js``: the water surface of ``surface.js`` or the sphere impostors
with their colour maps, background, tank outline with its periodic faces dashed, the scene's
obstacles, floor) in headless Chromium, driven by Playwright. ``--look`` picks the look
(:data:`LOOKS`; the surface by default, :data:`DEFAULT_LOOK`). ``viewer/static/render.html``
and ``still.js`` are that page without the server; its files are handed to the browser by a
Playwright route from the static folder (no port is opened). For every frame, Python reads
the ``.npz``, computes the colour values, hands them to the page (base64 float32), waits
for the page to draw and composite, and takes a screenshot of the viewport.

Colours: the viewer scales each frame's colour field over its own 1st..99th percentile; a
movie would flicker with that, so here one range serves every frame, the same percentiles
over up to :data:`RANGE_SAMPLE_FRAMES` frames spread over the whole run (or ``--color-range``).

Outputs are whole files only. Stills are ``OUT/frame_NNNNNN.png`` (the run's frame numbers),
each written atomically, with ``OUT/render.json`` recording the options they were drawn with:
a rerun with the same options skips the PNGs already there, one with other options removes
them and draws again. An MP4 (H.264, yuv420p, by imageio-ffmpeg's ffmpeg) is written under a
temporary name in its folder and renamed when complete.

Playwright, Chromium and imageio-ffmpeg are needed only by this command; they are imported
when it runs.

The package: :mod:`.options` (what is asked for, and its checks), :mod:`.run_folder` (the
run as read), :mod:`.colours`, :mod:`.page` (the browser), :mod:`.stills` and :mod:`.movie`
(the outputs), :mod:`.offline` (:func:`render`, which ties them together) and
:mod:`.command` (the command line; ``python -m hybridfluid.render`` runs it alone).
"""

from .colours import RANGE_SAMPLE_FRAMES, colour_range, normalised_colour
from .command import add_arguments, main
from .offline import render
from .options import (
    COLOR_MODES,
    DEFAULT_HEIGHT,
    DEFAULT_LOOK,
    DEFAULT_WIDTH,
    LOOKS,
    Camera,
    RenderError,
    RenderOptions,
    check_camera,
    parse_frames,
    parse_vector,
)
from .page import CHROMIUM_ARGS, StillRenderer, _chromium
from .run_folder import RunInfo, load_run
from .stills import OPTIONS_NAME

__all__ = [
    "CHROMIUM_ARGS",
    "COLOR_MODES",
    "DEFAULT_HEIGHT",
    "DEFAULT_LOOK",
    "DEFAULT_WIDTH",
    "LOOKS",
    "OPTIONS_NAME",
    "RANGE_SAMPLE_FRAMES",
    "Camera",
    "RenderError",
    "RenderOptions",
    "RunInfo",
    "StillRenderer",
    "_chromium",
    "add_arguments",
    "check_camera",
    "colour_range",
    "load_run",
    "main",
    "normalised_colour",
    "parse_frames",
    "parse_vector",
    "render",
]
