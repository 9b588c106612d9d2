"""``hybridfluid bench``: the engine's particle-steps per second at several particle counts."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ..params import ParamError
from ..scenes import SceneError, load_scene
from ._common import EXIT_OK, UserError, set_command
from .flags import add_precision, add_quiet, add_set, parse_overrides

MAX_BENCH_SECONDS = 3600.0


@dataclass(frozen=True)
class BenchOptions:
    """``hybridfluid bench``'s command line, checked.

    Attributes:
        sizes: the particle counts to time.
        seconds: wall-clock seconds per size.
        precision: ``f32`` or ``f64``.
        scene: the scene to time.
        overrides: ``--set`` values (never ``particles``: the sizes set it).
        quiet: no status lines.
    """

    sizes: tuple[int, ...]
    seconds: float
    precision: str
    scene: str
    overrides: dict[str, Any]
    quiet: bool

    @classmethod
    def from_args(cls, args: argparse.Namespace, argv: Sequence[str]) -> BenchOptions:
        """The options of a parsed command line; :class:`UserError` for a bad one."""
        sizes = _parse_sizes(args.sizes)
        if not (math.isfinite(args.seconds) and 0 < args.seconds <= MAX_BENCH_SECONDS):
            raise UserError(
                f"--seconds {args.seconds:g}: expected a number of seconds > 0, at most "
                f"{MAX_BENCH_SECONDS:g}"
            )
        overrides = parse_overrides(args.overrides)
        if "particles" in overrides:
            raise UserError("--set particles: the benchmark's --sizes set the particle counts")
        return cls(sizes, args.seconds, args.precision, args.scene, overrides, args.quiet)


def add_parser(subparsers: Any) -> None:
    """The ``bench`` command and its arguments."""
    parser = subparsers.add_parser(
        "bench",
        help="benchmark the engine at several particle counts",
        description="Time the engine (particle-steps per second) at several particle counts.",
    )
    parser.add_argument(
        "--sizes",
        default="10000,50000,100000",
        metavar="N,N,...",
        help="particle counts, comma-separated (default 10000,50000,100000)",
    )
    parser.add_argument(
        "--seconds",
        type=float,
        default=3.0,
        metavar="S",
        help="wall-clock seconds to time each size (default 3)",
    )
    add_precision(parser, default="f32", help="precision (default f32)")
    parser.add_argument("--scene", default="dam_break", help="scene to time (default dam_break)")
    add_set(
        parser,
        help="override a parameter of the scene, e.g. --set solver=wcsph (the sizes set the "
        "particle count)",
    )
    add_quiet(parser, help="no status lines on stderr")
    set_command(parser, main, BenchOptions.from_args)


def _parse_sizes(text: str) -> tuple[int, ...]:
    """``--sizes``: particle counts (``10000,50000`` or ``10k,50k``); raises
    :class:`UserError`."""
    from ..bench import parse_sizes

    try:
        return parse_sizes(text)
    except ValueError as exc:
        raise UserError(f"--sizes {exc}") from None


def _say(line: str) -> None:
    """A status line on stderr (stdout is kept for the results)."""
    print(line, file=sys.stderr, flush=True)


def main(options: BenchOptions) -> int:
    """``hybridfluid bench``: the engine benchmark table."""
    overrides = options.overrides
    try:  # a bad name or value fails here, not after the benchmark module loads
        load_scene(options.scene, **overrides)
    except (SceneError, ParamError) as exc:
        raise UserError(str(exc)) from None
    # Imported here: the benchmark module pulls in more than the other commands need.
    from ..bench import format_table, run_engine_bench

    if not options.quiet:
        counts = ", ".join(f"{n:,}" for n in options.sizes)
        _say(
            f"benchmarking {options.scene} ({options.precision}"
            + "".join(f", {k}={v}" for k, v in overrides.items())
            + f") at {counts} particles, "
            f"about {options.seconds:g} s each..."
        )
    try:
        rows = run_engine_bench(
            options.sizes,
            scene=options.scene,
            precision=options.precision,
            seconds=options.seconds,
            overrides=overrides,
            progress=None if options.quiet else _say,
        )
    except (SceneError, ParamError) as exc:
        raise UserError(str(exc)) from None
    print(format_table(rows))
    return EXIT_OK
