"""The ``hybridfluid render`` command line: its arguments (:func:`add_arguments`), turned
into :class:`~.options.RenderOptions` at the edge, and :func:`main`."""

from __future__ import annotations

import argparse
import sys

from .offline import render
from .options import (
    COLOR_MODES,
    DEFAULT_COLOR,
    DEFAULT_HEIGHT,
    DEFAULT_LOOK,
    DEFAULT_WIDTH,
    LOOKS,
    PROG,
    Camera,
    RenderError,
    RenderOptions,
    parse_range,
    parse_vector,
)
from .stills import OPTIONS_NAME

_EPILOG = f"""\
output:
  --out movie.mp4   one H.264 (yuv420p) file, written under a temporary name and renamed
                    when complete; an existing file needs --overwrite
  --out DIR         PNG stills DIR/frame_NNNNNN.png (the run's frame numbers), each written
                    whole, and DIR/{OPTIONS_NAME} with the options: a rerun with the same
                    options skips the PNGs already there, other options draw them all again

camera:
  The default is the live viewer's opening view of the run's box; the camera used is printed,
  ready to edit: --camera-eye X,Y,Z --camera-target X,Y,Z --fov DEG (metres, y up; any one
  alone keeps the others' defaults).

look:
  --look surface (the default) draws a water surface: the particles' depth smoothed into one
  sheet, shaded with reflection of a sky, refraction of what lies behind and absorption by its
  thickness (the live viewer's surface look; colour by thickness, --color-by is not used).
  --look particles draws every particle as a bead coloured by --color-by. In software WebGL
  (SwiftShader) a surface frame took 1.3x (50k particles) to 4.6x (20k) a particles frame;
  the whole command drew 1.28 frames/s against 2.93 (20k particles, 1280x720).

colours (--look particles):
  One range for every frame (the viewer's 1st..99th percentile, over the whole run), so a
  movie does not flicker; --color-range LO,HI sets it (m/s, kg/m^3 or Pa).

examples:
  hybridfluid render runs/dam --out dam.mp4
  hybridfluid render runs/dam --out beads.mp4 --look particles --color-by pressure
  hybridfluid render runs/dam --out stills --frames 0:100:10 --width 1920 --height 1080
  hybridfluid render runs/dam --out top.mp4 --camera-eye 0.8,3,0.9 --camera-target 0.8,0,0.2
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``render`` subcommand's arguments (its description and epilog included)."""
    parser.description = (
        "Render a run folder's frames as an MP4 or PNG stills, with the live viewer's look "
        "(its own renderer, in headless Chromium)."
    )
    parser.epilog = _EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a run folder (hybridfluid run --out)")
    parser.add_argument(
        "--out", required=True, metavar="PATH", help="a .mp4 file, or a folder for PNG stills"
    )
    parser.add_argument(
        "--frames",
        metavar="RANGE",
        help="START:STOP[:STEP] over the run's frames, STOP exclusive, or one FRAME (default all)",
    )
    parser.add_argument(
        "--width", type=int, default=DEFAULT_WIDTH, help=f"px (default {DEFAULT_WIDTH})"
    )
    parser.add_argument(
        "--height", type=int, default=DEFAULT_HEIGHT, help=f"px (default {DEFAULT_HEIGHT})"
    )
    parser.add_argument(
        "--fps", type=float, help="the movie's frame rate (default the run's, from manifest.json)"
    )
    parser.add_argument(
        "--look",
        default=DEFAULT_LOOK,
        metavar="LOOK",
        help=f"{' | '.join(LOOKS)} (default {DEFAULT_LOOK})",
    )
    parser.add_argument(
        "--color-by",
        default=DEFAULT_COLOR,
        metavar="MODE",
        help=f"{' | '.join(COLOR_MODES)} (default {DEFAULT_COLOR}, as the viewer; particles only)",
    )
    parser.add_argument("--color-range", metavar="LO,HI", help="values at the colour map's ends")
    parser.add_argument("--camera-eye", metavar="X,Y,Z", help="camera position, m")
    parser.add_argument("--camera-target", metavar="X,Y,Z", help="the point looked at, m")
    parser.add_argument("--fov", type=float, help="vertical field of view, degrees (default 40)")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing .mp4, or redraw all stills"
    )
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bar or notes")


def _options(args: argparse.Namespace) -> RenderOptions:
    """The options of a parsed command line; :class:`RenderError` for a bad number."""
    color_range = None if args.color_range is None else parse_range(args.color_range)
    eye = None if args.camera_eye is None else parse_vector(args.camera_eye, "--camera-eye")
    target = (
        None if args.camera_target is None else parse_vector(args.camera_target, "--camera-target")
    )
    return RenderOptions(
        width=args.width,
        height=args.height,
        look=args.look,
        color_by=args.color_by,
        color_range=color_range,
        camera=Camera(eye=eye, target=target, fov=args.fov),
    )


def main(args: argparse.Namespace) -> int:
    """Run ``hybridfluid render`` with parsed ``args``; the exit code (2: a user mistake)."""
    try:
        summary = render(
            args.run_dir,
            args.out,
            options=_options(args),
            frames=args.frames,
            fps=args.fps,
            overwrite=args.overwrite,
            quiet=args.quiet,
        )
    except RenderError as exc:
        print(f"hybridfluid: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"{PROG}: interrupted (the PNGs written are whole and a rerun goes on from them; "
            "an unfinished .mp4 is not kept)",
            file=sys.stderr,
        )
        return 130
    if not args.quiet:
        rate = summary["frames_per_second"]
        done = f"{summary['rendered']} frame(s) rendered"
        if rate:
            done += f" in {summary['seconds']:.1f} s ({rate:.2f} frames/s)"
        if summary["skipped"]:
            done += f", {summary['skipped']} already there"
        print(f"{PROG}: {done} -> {summary['out']}", file=sys.stderr)
    return 0
