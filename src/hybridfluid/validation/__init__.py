"""Validation: the simulator against published results and exact solutions
(``hybridfluid validate``; docs/validation.md).

    >>> from hybridfluid.validation import CASES, run_validation
    >>> results = run_validation(["hydrostatic"], resolution=20, out_dir="validation-report")
    ... # doctest: +SKIP

Each case (:data:`CASES`) runs one built-in scene, ``scenes/validate_NAME.toml`` (so
``hybridfluid view validate_hydrostatic`` shows it), at a resolution R: R particle spacings
across the case's characteristic length. The report (:mod:`.report`) is written to
``out_dir``: ``report.md`` and ``report.html``, ``results.json``, and per case its PNG plots
and CSV series.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..params import unknown_key_message
from .cases import CASES, QUICK_FRACTION, Case
from .model import CaseResult, Metric, Panel, Plot, Series, Shape

__all__ = [
    "CASES",
    "DEFAULT_RESOLUTION",
    "MAX_RESOLUTION",
    "MIN_RESOLUTION",
    "QUICK_FRACTION",
    "Case",
    "CaseResult",
    "Metric",
    "Panel",
    "Plot",
    "Series",
    "Shape",
    "ResolutionError",
    "check_case",
    "check_names",
    "check_resolution",
    "run_validation",
]

DEFAULT_RESOLUTION = 20
"""R of every case by default: the resolution at which the tolerances are promised."""
MIN_RESOLUTION = 4
MAX_RESOLUTION = 200
"""At R = 200 the 3D obstacle case has 24 million particles."""

COMPILE_NOTE_S = 3.0
COMPILE_NOTE = (
    "compiling the simulation kernels (the first run only: a few minutes on 2 cores; later "
    "runs load them from Numba's cache in a second)..."
)


def check_names(names: Sequence[str] | None) -> list[str]:
    """The case names to run (all when ``names`` is empty or None), in the given order,
    each once; raises ValueError naming an unknown one and the known ones."""
    if not names:
        return list(CASES)
    out: list[str] = []
    for name in names:
        if name not in CASES:
            raise ValueError(unknown_key_message(name, list(CASES), "validation case"))
        if name not in out:
            out.append(name)
    return out


def check_resolution(resolution: int) -> int:
    """``resolution`` if it is a whole number in the allowed range; raises ValueError."""
    if (
        isinstance(resolution, bool)
        or not isinstance(resolution, int)
        or not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION
    ):
        raise ValueError(
            f"resolution {resolution!r}: expected a whole number from {MIN_RESOLUTION} to "
            f"{MAX_RESOLUTION} (particle spacings across each case's characteristic length; "
            f"default {DEFAULT_RESOLUTION})"
        )
    return resolution


class ResolutionError(ValueError):
    """A case cannot run at the requested resolution (the solver refuses its set-up)."""


def check_case(name: str, resolution: int, backend: str = "numba") -> None:
    """Raise :class:`ResolutionError` if case ``name`` cannot run at ``resolution``, with
    the solver's reason and the smallest resolution above it that works (up to 2R)."""
    from ..params import ParamError
    from ..scenes import SceneError

    case = CASES[name]
    try:
        case.check(resolution, backend)
    except (ParamError, SceneError) as exc:
        works = None
        for r in range(resolution + 1, min(2 * resolution, MAX_RESOLUTION) + 1):
            try:
                case.check(r, backend)
            except (ParamError, SceneError):
                continue
            works = r
            break
        hint = f"; it runs from resolution {works} on" if works else ""
        raise ResolutionError(
            f"case {name!r} cannot run at resolution {resolution}: {exc}{hint}"
        ) from None


def run_validation(
    names: Sequence[str] | None = None,
    resolution: int = DEFAULT_RESOLUTION,
    out_dir: str | Path = "validation-report",
    progress: bool = True,
    *,
    quick: bool = False,
    backend: str = "numba",
    overrides: dict[str, Any] | None = None,
    on_result: Callable[[CaseResult], None] | None = None,
) -> list[CaseResult]:
    """Run the cases ``names`` (all by default) at ``resolution`` and write the report to
    ``out_dir`` (created; files there overwritten), after each case, so that an
    interrupted run leaves the report of the cases done.

    ``progress``: a tqdm bar on stderr over each case's simulated time. ``quick``: each
    case runs to :data:`QUICK_FRACTION` of its duration and no tolerance is checked (a
    smoke test). ``overrides``: scene keys or parameters applied to every case's scene (for
    experiments; the report lists the settings used). ``on_result(result)`` is called as
    each case ends. A case that blows up is reported as failed; the others still run.
    """
    from . import report

    selected = check_names(names)
    check_resolution(resolution)
    if overrides is None:  # overrides may change what the solver accepts: checked as run
        for name in selected:
            check_case(name, resolution, backend)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: list[CaseResult] = []
    note: threading.Timer | None = None
    for k, name in enumerate(selected):
        case = CASES[name]
        bar = _bar(case, quick) if progress else None
        if bar is not None and k == 0:
            note = threading.Timer(
                COMPILE_NOTE_S, bar.write, args=(COMPILE_NOTE,), kwargs={"file": sys.stderr}
            )
            note.daemon = True
            note.start()

        def tick(t: float, bar: Any = bar) -> None:
            nonlocal note
            if note is not None:
                note.cancel()
                note = None
            if bar is not None:
                bar.update(max(0.0, min(t, bar.total) - bar.n))

        wall0 = time.perf_counter()
        try:
            result = case.run(
                resolution, quick=quick, backend=backend, tick=tick, overrides=overrides
            )
        finally:
            if note is not None:
                note.cancel()
                note = None
            if bar is not None:
                bar.close()
        result.wall_seconds = time.perf_counter() - wall0
        results.append(result)
        report.write_case_files(result, out)
        report.write_summary(results, out)
        if on_result is not None:
            on_result(result)
    return results


def _bar(case: Case, quick: bool) -> Any:
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(
        total=case.total_time(quick),
        desc=case.name,
        bar_format="{desc} t = {n:.3f}/{total:.3f} s |{bar}| {elapsed}<{remaining}",
        file=sys.stderr,
        mininterval=0.2 if tty else 10.0,
        dynamic_ncols=tty,
        leave=True,
    )
