"""The colour values handed to the page: one range for every frame of a run (a movie does
not flicker), each frame's field mapped to [0, 1] over it."""

from __future__ import annotations

import numpy as np

from hybridfluid.io.frames import Frame, read_frame
from hybridfluid.viewer.protocol import colour_scalar

from .run_folder import RunInfo

#: The colour range is taken over at most this many frames, spread evenly over the run.
RANGE_SAMPLE_FRAMES = 64
RANGE_PERCENTILES = (1.0, 99.0)  # as the viewer's encode_frame


def colour_range(run: RunInfo, mode: str) -> tuple[float, float]:
    """The 1st..99th percentile of the colour field over up to RANGE_SAMPLE_FRAMES frames
    spread evenly over the whole run (not only the frames rendered: the stills of one run
    then share one scale whichever frames are drawn)."""
    if mode == "plain":
        return (0.0, 1.0)
    n = len(run.frames)
    picks = np.unique(np.linspace(0, n - 1, min(n, RANGE_SAMPLE_FRAMES)).round().astype(int))
    values = []
    for k in picks:
        frame = read_frame(run.frames[k][1])
        values.append(colour_scalar(mode, frame.v, frame.rho, frame.p))
    lo, hi = (float(c) for c in np.percentile(np.concatenate(values), RANGE_PERCENTILES))
    if not hi > lo:
        hi = lo + 1.0  # a uniform field (a fluid at rest): one colour, not a division by 0
    return (lo, hi)


def normalised_colour(frame: Frame, mode: str, value_range: tuple[float, float]) -> np.ndarray:
    """The frame's colour field mapped to [0, 1] over ``value_range`` (float32)."""
    if mode == "plain":
        return np.zeros(frame.n, dtype=np.float32)
    lo, hi = value_range
    c = colour_scalar(mode, frame.v, frame.rho, frame.p)
    return np.clip((c - np.float32(lo)) / np.float32(hi - lo), 0.0, 1.0).astype(np.float32)
