"""The live viewer: a local aiohttp server (HTTP + WebSocket on one port) and a three.js page.

The protocol is defined in :mod:`hybridfluid.viewer.protocol`; the server in
:mod:`hybridfluid.viewer.server` (imported lazily: aiohttp loads only when the viewer runs).
:func:`show` is the live view inline in a notebook (:mod:`hybridfluid.viewer.notebook`).
"""

from __future__ import annotations

import os
from typing import Any

__all__ = ["show"]

# In the viewer's process OpenMP threads that wait for work sleep rather than spin (unless
# the user chose otherwise), set before Numba starts its threads: the browser drawing the
# page shares the cores, and spinning threads took its time slices from each other.
# Measured on 2 cores beside one busy process (2026-12-18, Zen 3; benchmarks/bench_pairs.py
# at 10k and `hybridfluid bench --set solver=flip` at 20k, ms per substep): WCSPH 5.61 ->
# 3.92, accurate 35.3 -> 16.5, FLIP 28.0 -> 15.2. On a quiet machine it cost WCSPH ~4 % and
# FLIP 0-30 % (its pressure solve runs many short parallel loops; the runs varied), so
# headless runs keep OpenMP's own default. GOMP_SPINCOUNT=10000 recovered less under load.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def show(sim: Any, **options: Any) -> Any:
    """The live viewer of ``sim`` (a :class:`~hybridfluid.Simulation`) inline in a notebook's
    output (Jupyter, VS Code), following it as the notebook steps it; options ``width``,
    ``height``, ``port``, ``display``: :func:`hybridfluid.viewer.notebook.show`. Returns the
    view; ``close()`` it."""
    from .notebook import show as _show

    return _show(sim, **options)
