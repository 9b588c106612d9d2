"""What a validation case returns: its metrics (checked or for information), the simulated
series (written as CSV), the plots (declared here, drawn by :mod:`.report`), the settings.

Plots are data, not matplotlib figures, so that a case result can be built by hand (the
tests do) and the report writer alone imports matplotlib.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["CaseResult", "Metric", "Panel", "Plot", "Series", "Shape"]


@dataclass
class Metric:
    """One number a case measures. With a ``tolerance`` it is checked (``value <=
    tolerance`` passes); without, it is information."""

    name: str
    """What it is, for the tables, e.g. 'front position error max |Z_sim - Z_ref|'."""
    value: float | None
    """In the metric's ``unit`` (a percentage is stored as percent); None: not measured."""
    unit: str = ""
    tolerance: float | None = None
    short: str = ""
    """The few words of the one-line summary, e.g. 'bottom pressure'."""
    definition: str = ""
    """How it is computed, for the report."""
    checked: bool = True
    """False in a --quick run: the value is shown, the tolerance is not applied."""
    detail: bool = False
    """Shown in the case's own table only, not in the report's summary."""

    @property
    def passed(self) -> bool | None:
        """True/False against the tolerance; None for information or an unchecked run."""
        if self.tolerance is None or not self.checked:
            return None
        # a Python bool, also for NumPy values: the case's verdict tests `is False`
        return bool(
            self.value is not None and math.isfinite(self.value) and self.value <= self.tolerance
        )

    @property
    def verdict(self) -> str:
        """PASS, FAIL, 'info' or 'not checked'."""
        if self.tolerance is None:
            return "info"
        if not self.checked:
            return "not checked"
        return "PASS" if self.passed else "FAIL"

    def value_text(self) -> str:
        return _number(self.value, self.unit)

    def tolerance_text(self) -> str:
        return "-" if self.tolerance is None else "<= " + _number(self.tolerance, self.unit)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "value": _finite(self.value),
            "unit": self.unit,
            "tolerance": self.tolerance,
            "passed": self.passed,
            "verdict": self.verdict,
            "definition": self.definition,
        }


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _number(x: float | None, unit: str) -> str:
    if x is None or not math.isfinite(x):
        return "n/a"
    text = f"{x:.0f}" if float(x).is_integer() and abs(x) < 1e6 else f"{x:.3g}"
    return f"{text} {unit}".strip()


@dataclass
class Series:
    """One curve of a panel: ``style`` 'line', 'dashed', 'markers' (reference data),
    'crosses' or 'points' (a particle scatter); ``color`` a matplotlib colour or None (the
    cycle's next)."""

    label: str
    x: np.ndarray
    y: np.ndarray
    style: str = "line"
    color: str | None = None


@dataclass
class Shape:
    """An outline drawn on a panel: a 'rect' (``lo``, ``hi`` corners) or a 'circle'
    (``lo`` the centre, ``radius``)."""

    kind: str
    lo: tuple[float, float]
    hi: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0


@dataclass
class Panel:
    """One set of axes."""

    title: str
    xlabel: str
    ylabel: str
    series: list[Series] = field(default_factory=list)
    shapes: list[Shape] = field(default_factory=list)
    xlim: tuple[float, float] | None = None
    ylim: tuple[float, float] | None = None
    equal_aspect: bool = False
    logy: bool = False
    hlines: list[tuple[float, str]] = field(default_factory=list)
    """Horizontal lines (y, label), e.g. a tolerance."""


@dataclass
class Plot:
    """One PNG: ``name``.png in the case's folder, its panels in rows of ``columns``
    (default: all side by side), each ``panel_size`` inches (width, height)."""

    name: str
    caption: str
    panels: list[Panel]
    columns: int | None = None
    panel_size: tuple[float, float] = (5.2, 4.2)


@dataclass
class CaseResult:
    """The outcome of one validation case."""

    name: str
    title: str
    description: str
    """The set-up and the reference, a paragraph."""
    resolution: int
    characteristic_length: str
    """e.g. 'a = 0.05715 m (the column width)'."""
    metrics: list[Metric] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)
    tables: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    """CSV files of the simulated series: name -> columns of equal length."""
    plots: list[Plot] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    wall_seconds: float = 0.0
    quick: bool = False
    error: str | None = None
    """Why the case did not finish (a blow-up), else None."""

    @property
    def checked(self) -> list[Metric]:
        """The metrics with a tolerance."""
        return [m for m in self.metrics if m.tolerance is not None]

    @property
    def passed(self) -> bool | None:
        """False if it failed to finish or a checked metric failed; None when nothing was
        checked (--quick); else True."""
        if self.error is not None:
            return False
        verdicts = [m.passed for m in self.checked]
        if any(v is False for v in verdicts):
            return False
        if not verdicts or any(v is None for v in verdicts):
            return None
        return True

    @property
    def verdict(self) -> str:
        """PASS, FAIL or 'not checked'."""
        return {True: "PASS", False: "FAIL", None: "not checked"}[self.passed]

    def summary_line(self) -> str:
        """'hydrostatic: PASS (bottom pressure 0.4 % off, density 0.3 %) 12.3 s'."""
        if self.error is not None:
            what = f"did not finish: {self.error}"
        else:
            # a case with nothing to check (a report) lists its headline figures
            shown = self.checked or [m for m in self.metrics if m.short]
            what = ", ".join(
                f"{m.short or m.name} {m.value_text()}"
                + ("" if m.passed is not False else f" > {_number(m.tolerance, m.unit)}")
                for m in shown
            )
        return f"{self.name}: {self.verdict} ({what}) {self.wall_seconds:.1f} s"
