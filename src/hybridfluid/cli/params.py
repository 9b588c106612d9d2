"""``hybridfluid params``: the reference of every scene key and parameter."""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ..params import PARAM_SPECS, ParamSpec, default_text, markdown_table
from ..scenes import SCENE_SPECS
from ._common import EXIT_OK, set_command


@dataclass(frozen=True)
class ParamsOptions:
    """``hybridfluid params``'s command line: ``markdown``, the reference as a table."""

    markdown: bool

    @classmethod
    def from_args(cls, args: argparse.Namespace, argv: Sequence[str]) -> ParamsOptions:
        """The options of a parsed command line."""
        return cls(markdown=args.markdown)


def add_parser(subparsers: Any) -> None:
    """The ``params`` command and its arguments."""
    parser = subparsers.add_parser(
        "params",
        help="list every parameter (name, unit, default, range, help)",
        description="List every parameter that a scene's [params] table or --set accepts.",
    )
    parser.add_argument(
        "--markdown", action="store_true", help="print the reference as a Markdown table"
    )
    set_command(parser, main, ParamsOptions.from_args)


def main(options: ParamsOptions) -> int:
    """``hybridfluid params``: the parameter reference, as text or Markdown."""
    if options.markdown:
        sys.stdout.write(markdown_table())
        return EXIT_OK
    wrap = textwrap.TextWrapper(width=96, initial_indent=" " * 6, subsequent_indent=" " * 6)
    print("Scene keys and parameters, set in a scene file or with --set KEY=VALUE.")
    print("live: can change while the simulation runs (the viewer's sliders); reset: cannot.")
    groups: dict[str, list[ParamSpec]] = {"scene": list(SCENE_SPECS.values())}
    for spec in PARAM_SPECS.values():
        groups.setdefault(spec.group, []).append(spec)
    for group, specs in groups.items():
        print(f"\n[{group}]")
        for spec in specs:
            unit = f" ({spec.unit})" if spec.unit else ""
            live = "live" if spec.live else "reset"
            print(f"  {spec.name}{unit}  default {default_text(spec)}; {spec.range_text()}; {live}")
            print(wrap.fill(spec.help))
    return EXIT_OK
