"""What every command of the command line shares: the exit codes, the user-mistake error,
the parser whose usage errors are one line, and the lines a command prints on stderr."""

from __future__ import annotations

import argparse
import platform
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _dist_version
from typing import Any, NoReturn, TypeVar

from .. import __version__

PROG = "hybridfluid"

# Exit codes (see the package docstring).
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_BLEW_UP = 3
EXIT_INTERRUPTED = 130

Options = TypeVar("Options")


class UserError(Exception):
    """A mistake on the command line or in its inputs: reported as one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one ``hybridfluid: error:`` line.

    argparse would print the whole usage block before the message; a single line (with a
    pointer to --help) is easier to read and to grep for in scripts and logs.
    """

    def error(self, message: str) -> NoReturn:
        """Report a usage error on one line and exit with code 2."""
        self.exit(EXIT_USAGE, f"{PROG}: error: {message} (see {self.prog} --help)\n")


def set_command(
    parser: argparse.ArgumentParser,
    main: Callable[[Options], int],
    options: Callable[[argparse.Namespace, Sequence[str]], Options],
) -> None:
    """Make ``main(options(args, argv))`` the command of ``parser``: the Namespace becomes
    the command's typed options at the edge (``argv``: the whole command line, for those
    that record it)."""
    parser.set_defaults(func=lambda args, argv: main(options(args, argv)))


def error(message: str) -> None:
    """Print one error line to stderr (newlines in a library message are folded)."""
    one_line = " ".join(str(message).split())
    print(f"{PROG}: error: {one_line}", file=sys.stderr)


def note(message: str) -> None:
    """One note line on stderr."""
    print(f"{PROG}: note: {' '.join(message.split())}", file=sys.stderr, flush=True)


def exit_code(code: Any) -> int:
    """The integer exit code of a SystemExit's ``code``."""
    if code is None:
        return EXIT_OK
    return code if isinstance(code, int) else EXIT_USAGE


def dist(name: str) -> str:
    """The installed version of a distribution, from its metadata (no import needed)."""
    try:
        return _dist_version(name)
    except PackageNotFoundError:
        return "not installed"


def versions_text() -> str:
    """The package version with those of its engine's dependencies."""
    return (
        f"{PROG} {__version__} (numpy {dist('numpy')}, numba {dist('numba')}, "
        f"Python {platform.python_version()})"
    )
