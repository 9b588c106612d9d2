"""``hybridfluid export``: a run folder's frames as VTK, PLY, CSV or NPZ files, and its
fluid surface as triangle meshes (splashsurf)."""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._common import EXIT_OK, UserError, set_command
from .flags import add_fields, add_quiet

_EPILOG = """\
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


@dataclass(frozen=True)
class SurfaceOptions:
    """``--surface-*``: the surface reconstruction's settings, lengths in particle radii."""

    format: str
    smoothing_length: float
    cube_size: float
    threshold: float
    smoothing_iterations: int


@dataclass(frozen=True)
class ExportOptions:
    """``hybridfluid export``'s command line.

    Attributes:
        run_dir: the run folder.
        formats: ``--format`` as given (comma-separated), None when not given.
        fields: ``--fields`` as given, None: all.
        surface: the surface meshes' settings; None without ``--surface``.
        quiet: no progress bars.
    """

    run_dir: Path
    formats: str | None
    fields: str | None
    surface: SurfaceOptions | None
    quiet: bool

    @classmethod
    def from_args(cls, args: argparse.Namespace, argv: Sequence[str]) -> ExportOptions:
        """The options of a parsed command line."""
        surface = None
        if args.surface:
            surface = SurfaceOptions(
                format=args.surface_format,
                smoothing_length=args.surface_smoothing_length,
                cube_size=args.surface_cube_size,
                threshold=args.surface_threshold,
                smoothing_iterations=args.surface_smoothing_iterations,
            )
        return cls(Path(args.run_dir), args.formats, args.fields, surface, args.quiet)


def add_parser(subparsers: Any) -> None:
    """The ``export`` command and its arguments."""
    parser = subparsers.add_parser(
        "export",
        help="export a run's frames for ParaView, Blender, Houdini, spreadsheets",
        description="Export the frames of a run folder (written by 'hybridfluid run --out')\n"
        "into RUN_DIR/export/FORMAT/, one file per frame. Frames already exported with the\n"
        "same fields are skipped, so an interrupted export can simply be run again.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a run folder")
    parser.add_argument(
        "--format",
        dest="formats",
        metavar="FORMATS",
        help="vtk, ply, csv or npz; comma-separated for several (e.g. ply,vtk)",
    )
    add_fields(
        parser,
        help="per-particle fields besides the positions: velocity, speed, density, pressure "
        "(comma-separated; default all)",
    )
    surf = parser.add_argument_group(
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
    add_quiet(parser, help="no progress bar")
    set_command(parser, main, ExportOptions.from_args)


def main(options: ExportOptions) -> int:
    """``hybridfluid export``."""
    from ..io.export import export_run, parse_fields, parse_formats
    from ..io.frames import frame_files

    if options.formats is None and options.surface is None:
        raise UserError(
            "--format is required: vtk, ply, csv or npz (comma-separated); or --surface"
        )
    try:
        formats = parse_formats(options.formats) if options.formats else ()
        fields = parse_fields(options.fields)
    except ValueError as exc:
        raise UserError(f"--format/--fields: {exc}") from None
    run_dir = options.run_dir
    try:
        n_frames = len(frame_files(run_dir))
    except FileNotFoundError as exc:
        raise UserError(f"RUN_DIR {str(run_dir)!r}: {exc}") from None
    if n_frames == 0:
        raise UserError(f"RUN_DIR {str(run_dir)!r} has no finished frames to export")
    jobs: list[tuple[str, Callable[..., Any]]] = [
        (fmt, functools.partial(export_run, run_dir, fmt, fields=fields)) for fmt in formats
    ]
    if options.surface is not None:
        jobs.append(("surface", _surface_job(options.surface, run_dir)))
    for name, job in jobs:
        bar = None
        if not options.quiet:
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


def _surface_job(surface: SurfaceOptions, run_dir: Path) -> Callable[..., Any]:
    """The surface export of ``hybridfluid export --surface``, its options checked first."""
    from ..io.export import export_surfaces

    try:
        from ..io.surface import options_for_run

        options = options_for_run(
            run_dir,
            smoothing_length=surface.smoothing_length,
            cube_size=surface.cube_size,
            iso_surface_threshold=surface.threshold,
            smoothing_iterations=surface.smoothing_iterations,
        )
    except (ValueError, TypeError, FileNotFoundError) as exc:
        raise UserError(f"--surface: {exc}") from None
    return functools.partial(export_surfaces, run_dir, options, suffix="." + surface.format)


def _bar_to(bar: Any, done: int, total: int) -> None:
    """Move a tqdm bar to ``done`` (of ``total``)."""
    bar.update(done - bar.n)
