"""The live viewer: a local aiohttp server (HTTP + WebSocket on one port) and a three.js page.

The protocol is defined in :mod:`hybridfluid.viewer.protocol`; the server in
:mod:`hybridfluid.viewer.server` (imported lazily: aiohttp loads only when the viewer runs).
:func:`show` is the live view inline in a notebook (:mod:`hybridfluid.viewer.notebook`).
"""

from __future__ import annotations

from typing import Any

__all__ = ["show"]


def show(sim: Any, **options: Any) -> Any:
    """The live viewer of ``sim`` (a :class:`~hybridfluid.Simulation`) inline in a notebook's
    output (Jupyter, VS Code), following it as the notebook steps it; options ``width``,
    ``height``, ``port``, ``display``: :func:`hybridfluid.viewer.notebook.show`. Returns the
    view; ``close()`` it."""
    from .notebook import show as _show

    return _show(sim, **options)
