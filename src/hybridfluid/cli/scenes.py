"""``hybridfluid scenes``: the built-in scenes with their particle counts."""

from __future__ import annotations

from typing import Any

from ..scenes import builtin_scene_names, load_scene
from ._common import EXIT_OK, set_command


def add_parser(subparsers: Any) -> None:
    """The ``scenes`` command (no arguments)."""
    parser = subparsers.add_parser(
        "scenes",
        help="list the built-in scenes",
        description="List the built-in scenes with their particle counts and descriptions.",
    )
    set_command(parser, main, lambda args, argv: None)


def main(options: None = None) -> int:
    """``hybridfluid scenes``: each built-in scene with its particle count."""
    from ..scenes import resolve

    rows = []
    for name in builtin_scene_names():
        scene = load_scene(name)
        n = resolve(scene).positions.shape[0]
        rows.append((name, f"{n:,}", scene.description))
    width = max(len(r[0]) for r in rows)
    print("Built-in scenes (run one with 'hybridfluid run NAME'; --set particles=N to resize):")
    for name, n, description in rows:
        print(f"  {name:<{width}}  {n:>7} particles  {description}")
    return EXIT_OK
