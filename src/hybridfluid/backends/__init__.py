"""Compute backends, chosen by name. Each provides the services of :class:`.base.Backend`
(the sorted buffers, binning, equations of state, reductions, write-back, pointer forcing)
over its own memory; each method's kernels for it live in the method's folder
(``solver/<method>/<backend>.py``).

- ``numba``: the CPU backend (the default of the library).
- ``warp``: NVIDIA Warp, on a CUDA GPU if there is one, else on Warp's CPU device (for tests).
  It is *device-resident*: ``resident = True``, and the state stays on the device between
  steps; the simulation asks for copies through ``adopt_state``, ``download`` and
  ``host_changed`` (see :mod:`.warp_backend`).

``resolve_backend("auto")`` picks ``warp`` where Warp is installed and a CUDA device is
present, ``numba`` otherwise.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.util
from typing import Any

__all__ = ["BACKENDS", "BackendError", "cuda_device_present", "make_backend", "resolve_backend"]

BACKENDS = ("numba", "warp")
"""The backend names make_backend takes (resolve_backend also takes "auto")."""


class BackendError(ValueError):
    """A backend cannot run here or with these settings (the message says why and the way
    out)."""


def make_backend(name: str, n: int, dtype: Any, *, device: str | None = None):
    """A backend instance for ``n`` particles of float type ``dtype``; imported lazily so
    that a backend's heavy dependencies load only when it is used. ``device`` is for the
    warp backend (a Warp device name; default CUDA if present, else its CPU device)."""
    if name == "numba":
        from .numba_backend import NumbaBackend

        return NumbaBackend(n, dtype)
    if name == "warp":
        if not warp_installed():
            raise BackendError("the warp backend needs NVIDIA Warp: pip install warp-lang")
        from .warp_backend import WarpBackend

        return WarpBackend(n, dtype, device=device)
    raise ValueError(f"unknown backend {name!r}: expected one of {', '.join(BACKENDS)}")


def warp_installed() -> bool:
    """Whether the ``warp`` package (warp-lang) can be imported."""
    return importlib.util.find_spec("warp") is not None


@functools.lru_cache(maxsize=1)
def cuda_device_present() -> bool:
    """Whether the CUDA driver loads and reports at least one device. Asked of the driver
    library directly (cuInit, cuDeviceGetCount), without importing Warp: that keeps
    ``auto`` silent and quick on machines without a GPU (Warp's own start-up prints a
    warning there)."""
    for lib in ("libcuda.so.1", "libcuda.so", "nvcuda.dll"):
        try:
            cuda = ctypes.CDLL(lib)
        except OSError:
            continue
        count = ctypes.c_int(0)
        try:
            if cuda.cuInit(0) != 0:
                return False
            return cuda.cuDeviceGetCount(ctypes.byref(count)) == 0 and count.value > 0
        except AttributeError:
            return False
    return False


def resolve_backend(name: str, *, precision: str | None = None, solver: str | None = None) -> str:
    """A backend name from a requested one: ``"auto"`` is ``"warp"`` where Warp is
    installed and a CUDA device is present, else ``"numba"`` (also for ``precision="f64"``,
    which the warp backend does not run, and for a ``solver`` without Warp kernels: one
    whose class's ``backends`` lacks 'warp'); the others are returned as they are
    (ValueError for an unknown name)."""
    if name == "auto":
        from ..solver import SOLVERS  # the solvers name the backends they have kernels for

        cls = SOLVERS.get(solver) if solver is not None else None
        if precision == "f64" or (cls is not None and "warp" not in cls.backends):
            return "numba"
        return "warp" if warp_installed() and cuda_device_present() else "numba"
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}: expected one of {', '.join(BACKENDS)} or auto")
    return name
