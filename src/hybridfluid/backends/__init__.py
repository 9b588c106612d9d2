"""Compute backends, chosen by name. Each provides the same stages
(``bin``, ``density``, ``pressure``, ``forces``, ``integrate``) over its own buffers."""

from __future__ import annotations

from typing import Any

__all__ = ["BACKENDS", "make_backend"]

BACKENDS = ("numba",)


def make_backend(name: str, n: int, dtype: Any):
    """A backend instance for ``n`` particles of float type ``dtype``; imported lazily so
    that a backend's heavy dependencies load only when it is used."""
    if name == "numba":
        from .numba_backend import NumbaBackend

        return NumbaBackend(n, dtype)
    raise ValueError(f"unknown backend {name!r}: expected one of {', '.join(BACKENDS)}")
