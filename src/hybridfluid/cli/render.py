"""``hybridfluid render``: the command lives in :mod:`hybridfluid.render`, which declares its
arguments and turns them into its own options (:class:`hybridfluid.render.RenderOptions`)."""

from __future__ import annotations

from typing import Any

from ._common import set_command


def add_parser(subparsers: Any) -> None:
    """The ``render`` command; its arguments are :func:`hybridfluid.render.add_arguments`."""
    from .. import render  # light: Playwright and imageio are imported when a render starts

    parser = subparsers.add_parser(
        "render", help="render a run folder to an MP4 movie or PNG stills, with the viewer's look"
    )
    render.add_arguments(parser)
    set_command(parser, render.main, lambda args, argv: args)
