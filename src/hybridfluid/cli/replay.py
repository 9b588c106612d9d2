"""``hybridfluid replay``: the command lives in :mod:`hybridfluid.replay`, which declares its
arguments and reads them; here are its help texts."""

from __future__ import annotations

import argparse
from typing import Any

from ._common import set_command


def add_parser(subparsers: Any) -> None:
    """The ``replay`` command; its arguments are :func:`hybridfluid.replay.add_arguments`."""
    from .. import replay  # light: the engine is imported when a replay starts

    parser = subparsers.add_parser(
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
    replay.add_arguments(parser)
    set_command(parser, replay.main, lambda args, argv: args)
