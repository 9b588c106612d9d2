"""The ``hybridfluid`` command line: the live viewer, headless runs, exports and renders of
runs, the scene and parameter references, the engine benchmark, the validation report.

One module per command (:mod:`.run`, :mod:`.export`, :mod:`.render`, :mod:`.scenes`,
:mod:`.params`, :mod:`.bench`, :mod:`.view`, :mod:`.validate`, :mod:`.replay`), each with
``add_parser(subparsers)`` and ``main(options)``: the parsed Namespace becomes the command's
typed options at the edge. The flags several commands share are declared once, in
:mod:`.flags`. :func:`main` turns user mistakes into one ``hybridfluid: error: ...`` line
and exit code 2. Exit codes:

* 0: done;
* 1: the run failed writing its output (disk full, folder removed, ...); ``validate``: a
  checked tolerance failed or a case did not finish;
* 2: a user mistake (bad command line, unknown scene, bad ``--set``, bad path);
* 3: the simulation blew up;
* 130: interrupted with Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings
from collections.abc import Sequence

from ..params import ParamError
from ..scenes import MEMORY_LIMIT_VARIABLE, SceneError, SceneNameWarning
from . import bench, export, params, render, replay, run, scenes, validate, view
from ._common import (
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    PROG,
    Parser,
    UserError,
    error,
    exit_code,
    note,
    versions_text,
)
from .flags import parse_overrides

__all__ = ["UserError", "build_parser", "main", "parse_overrides"]

# The commands in the order of ``hybridfluid --help``.
COMMANDS = (run, export, render, scenes, params, bench, view, validate, replay)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    parser = Parser(
        prog=PROG,
        description="Hybrid Fluid: an SPH fluid simulator. Run a scene headless, list the "
        "scenes and parameters, or benchmark the engine.",
        epilog="Run 'hybridfluid COMMAND --help' for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=versions_text())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); return the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a usage error already reported
        return exit_code(exc.code)
    if args.command is None:
        error(
            "no command given: choose one of view, run, export, render, replay, validate, "
            "scenes, params, bench (see hybridfluid --help)"
        )
        return EXIT_USAGE
    try:
        with _notes_on_one_line():
            return args.func(args, argv)
    except (UserError, SceneError, ParamError) as exc:
        # SceneError and ParamError are the library's own user-facing errors: their messages
        # name the key and the allowed values, so they are shown as they are.
        error(str(exc))
        return EXIT_USAGE
    except MemoryError:
        # The scene loader refuses scenes over the memory limit before building them; this
        # is what is left (a limit set above the machine's memory, say).
        error(
            f"out of memory: this machine cannot hold the scene; lower particles or the "
            f"domain's size ({MEMORY_LIMIT_VARIABLE} sets the limit scenes are checked "
            f"against)"
        )
        return EXIT_USAGE
    except KeyboardInterrupt:
        # Ctrl-C outside a run's loop (while loading, compiling, listing): nothing to save.
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # `hybridfluid params | head`: the reader left; stop quietly, and point stdout at
        # /dev/null so that the interpreter's final flush does not complain either.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK


@contextlib.contextmanager
def _notes_on_one_line():
    """Show the library's notes to the user (a SceneNameWarning: a built-in scene name that
    is also a file here) as one ``hybridfluid: note:`` line each; other warnings as usual."""
    previous = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, SceneNameWarning):
            note(str(message))
        else:
            previous(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous
