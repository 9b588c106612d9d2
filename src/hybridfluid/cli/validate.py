"""``hybridfluid validate``: the validation cases run, and their report written."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ._common import EXIT_FAILED, EXIT_OK, UserError, error, set_command
from .flags import add_out, add_quiet


@dataclass(frozen=True)
class ValidateOptions:
    """``hybridfluid validate``'s command line.

    Attributes:
        cases: the cases named (none: all), not yet checked.
        resolution: particle spacings across each case's characteristic length.
        out: the report folder.
        list: list the cases instead of running them.
        quick: a smoke test, no tolerance checked.
        quiet: no progress bars.
    """

    cases: tuple[str, ...]
    resolution: int
    out: Path
    list: bool
    quick: bool
    quiet: bool

    @classmethod
    def from_args(cls, args: argparse.Namespace, argv: Sequence[str]) -> ValidateOptions:
        """The options of a parsed command line."""
        return cls(
            tuple(args.cases), args.resolution, Path(args.out), args.list, args.quick, args.quiet
        )


def add_parser(subparsers: Any) -> None:
    """The ``validate`` command and its arguments."""
    from ..validation import CASES, DEFAULT_RESOLUTION  # light: no engine, no matplotlib

    parser = subparsers.add_parser(
        "validate",
        help="run the validation cases and write a report (Markdown, HTML, PNG plots)",
        description="Run validation cases (the simulator against published data and exact\n"
        "solutions) and write a report: report.md and report.html (the same content), with\n"
        "PNG plots of simulation against reference, results.json, and per case the simulated\n"
        "series as CSV. Each case is a built-in scene (validate_NAME: 'hybridfluid view\n"
        "validate_hydrostatic' shows it). See docs/validation.md.",
        epilog="cases:\n"
        + "".join(f"  {name:<13} {case.list_line()}\n" for name, case in CASES.items())
        + "\nexit codes:\n  0 every checked tolerance passed, 1 one failed (or a case did "
        "not finish), 2 usage error, 130 interrupted\n\nexamples:\n"
        "  hybridfluid validate\n"
        "  hybridfluid validate hydrostatic poiseuille --resolution 12 --out /tmp/val\n"
        "  hybridfluid validate --quick --resolution 8   # a smoke test: no tolerance checked\n",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "cases",
        metavar="CASE",
        nargs="*",
        help="cases to run (default all): " + ", ".join(CASES),
    )
    parser.add_argument(
        "--resolution",
        type=int,
        default=DEFAULT_RESOLUTION,
        metavar="R",
        help=f"particle spacings across each case's characteristic length (default "
        f"{DEFAULT_RESOLUTION}, where the tolerances are promised; 4 or more)",
    )
    add_out(
        parser,
        default="validation-report",
        help="report folder (default validation-report; created, files there overwritten)",
    )
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="run each case to 20%% of its duration and check no tolerance (a smoke test; "
        "the report says so)",
    )
    add_quiet(parser, help="no progress bars")
    set_command(parser, main, ValidateOptions.from_args)


def main(options: ValidateOptions) -> int:
    """``hybridfluid validate``: run validation cases, write the report; exit 1 if a
    checked tolerance failed."""
    from ..validation import CASES, check_names, check_resolution, run_validation

    if options.list:
        width = max(len(name) for name in CASES)
        print("Validation cases (run them with 'hybridfluid validate [CASE ...]'):")
        for name, case in CASES.items():
            print(f"  {name:<{width}}  {case.list_line()}")
        return EXIT_OK
    try:
        names = check_names(options.cases)
    except ValueError as exc:
        raise UserError(f"CASE: {exc}") from None
    try:
        check_resolution(options.resolution)
    except ValueError as exc:
        raise UserError(f"--{exc}") from None
    out = options.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {str(out)!r}: {exc.strerror or exc}") from None
    from ..validation import ResolutionError

    try:
        results = run_validation(
            names,
            options.resolution,
            out,
            progress=not options.quiet,
            quick=options.quick,
            on_result=lambda r: print(r.summary_line(), flush=True),
        )
    except ResolutionError as exc:
        raise UserError(f"--resolution: {exc}") from None
    print(f"report: {out / 'report.md'} (and report.html, results.json)", flush=True)
    failed = [r for r in results if r.passed is False]
    if failed:
        for r in failed:
            what = r.error or ", ".join(
                f"{m.name} = {m.value_text()} (tolerance {m.tolerance_text()})"
                for m in r.checked
                if m.passed is False
            )
            error(f"validation failed: {r.name}: {what}")
        return EXIT_FAILED
    return EXIT_OK
