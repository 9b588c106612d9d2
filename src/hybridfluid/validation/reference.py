"""The reference data of the validation cases and the conventions that go with them.

The CSV files in ``data/`` are copies, unchanged, of ``shared/reference-data/``: their ``#``
header lines name the paper, where the digitised numbers come from, and the dimensionless
variables. Read them with :func:`read_reference`.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

__all__ = [
    "Reference",
    "dam_break_time",
    "dam_break_tau",
    "poiseuille_series",
    "read_reference",
    "reference_names",
]


@dataclass(frozen=True)
class Reference:
    """A reference CSV: its ``#`` header lines (sources, conventions) and its columns."""

    name: str
    header: tuple[str, ...]
    columns: dict[str, np.ndarray]

    def __getitem__(self, column: str) -> np.ndarray:
        return self.columns[column]


def _data_dir():
    return resources.files(__package__).joinpath("data")


def reference_names() -> list[str]:
    """The reference CSV files shipped with the package."""
    return sorted(p.name for p in _data_dir().iterdir() if p.name.endswith(".csv"))


def read_reference(name: str) -> Reference:
    """The reference CSV ``name`` (a file in ``validation/data/``)."""
    text = _data_dir().joinpath(name).read_text(encoding="utf-8")
    lines = text.splitlines()
    header = tuple(line[1:].strip() for line in lines if line.startswith("#"))
    body = [line for line in lines if line.strip() and not line.startswith("#")]
    names = [c.strip() for c in body[0].split(",")]
    data = np.loadtxt(io.StringIO("\n".join(body[1:])), delimiter=",", ndmin=2)
    return Reference(name, header, {c: data[:, k] for k, c in enumerate(names)})


def dam_break_time(t: float | np.ndarray, a: float, n2: int, g: float = 9.81):
    """Martin & Moyce's dimensionless time of the surge front, T = n t sqrt(g / a) with
    n^2 the column's height over its width: t sqrt(2 g / a) for n^2 = 2, t sqrt(g / a) for
    n^2 = 1 (the CSV headers say so)."""
    return np.asarray(t) * math.sqrt(n2 * g / a)


def dam_break_tau(t: float | np.ndarray, a: float, g: float = 9.81):
    """The dimensionless time of the residual height, tau = t sqrt(g / a) (no factor n)."""
    return np.asarray(t) * math.sqrt(g / a)


def poiseuille_series(
    y: float | np.ndarray, t: float, *, F: float, L: float, nu: float, terms: int = 200
) -> np.ndarray:
    """Start-up plane Poiseuille flow between plates y = 0 and y = L, driven from rest at
    t = 0 by a body force F (Morris, Fox & Zhu 1997; the formula of the CSV's header):

    u(y, t) = F / (2 nu) y (L - y)
              - sum_n 4 F L^2 / (nu pi^3 (2n+1)^3) sin((2n+1) pi y / L)
                exp(-(2n+1)^2 pi^2 nu t / L^2),   n = 0 .. terms - 1.
    """
    y = np.asarray(y, dtype=np.float64)
    u = F / (2.0 * nu) * y * (L - y)
    k = 2.0 * np.arange(terms, dtype=np.float64) + 1.0
    coeff = (
        4.0 * F * L * L / (nu * math.pi**3 * k**3) * np.exp(-(k**2) * math.pi**2 * nu * t / L**2)
    )
    return u - (coeff * np.sin(np.multiply.outer(y, k) * math.pi / L)).sum(axis=-1)
