"""Shared helpers for the tests."""

from __future__ import annotations

import numpy as np
import pytest

from hybridfluid.backends.numba_backend import NumbaBackend
from hybridfluid.state import ParticleState


def brute_pairs(x: np.ndarray, h: float) -> set[tuple[int, int]]:
    """All ordered pairs (i, j), i != j, closer than h: the brute-force twin of the grid."""
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    i, j = np.nonzero(d2 < h * h)
    return {(a, b) for a, b in zip(i.tolist(), j.tolist(), strict=True) if a != b}


def binned_backend(x: np.ndarray, v: np.ndarray, h: float, lo, hi, dtype=np.float64):
    """A backend with particles binned (sorted by cell); returns (backend, state)."""
    state = ParticleState.from_positions(x, dtype=dtype, rest_density=1000.0)
    state.vel[:] = v.T
    b = NumbaBackend(state.n, dtype)
    b.begin(state)
    b.bin(h, np.asarray(lo, float), np.asarray(hi, float))
    return b, state


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
