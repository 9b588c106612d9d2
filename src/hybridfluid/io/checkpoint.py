"""Checkpoints of a run: ``RUN_DIR/checkpoints/checkpoint.npz``, what ``hybridfluid run
--resume RUN_DIR`` continues from.

One file, replaced atomically each time (a run killed while writing it keeps the previous
one): the simulation's :meth:`~hybridfluid.Simulation.checkpoint` (time, step count, the
particle arrays in their own dtype, the live parameters changed from the scene's, as JSON,
and the arrays the solver carries, as ``solver_<name>``),
and the run loop's place: how many frames were written and the index of the next frame time.
A checkpoint is taken right after a frame is written, so a resumed run starts on a frame
time, exactly where the interrupted one was.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from hybridfluid.io.atomic import atomic_path

__all__ = [
    "CHECKPOINT_DIR",
    "CHECKPOINT_NAME",
    "checkpoint_path",
    "read_checkpoint",
    "write_checkpoint",
]

#: Sub-folder of a run folder holding the checkpoint.
CHECKPOINT_DIR = "checkpoints"
#: File name of the (latest) checkpoint.
CHECKPOINT_NAME = "checkpoint.npz"
_FORMAT = 1
_ARRAYS = ("pos", "vel", "rho", "p")
_SOLVER = "solver_"
"""The prefix of the solver's carried arrays in the file (``Simulation.checkpoint``'s
``solver``)."""


def checkpoint_path(run_dir: str | os.PathLike[str]) -> Path:
    """Where the checkpoint of ``run_dir`` lives."""
    return Path(run_dir) / CHECKPOINT_DIR / CHECKPOINT_NAME


def write_checkpoint(
    run_dir: str | os.PathLike[str], sim_checkpoint: dict[str, Any], *, frames: int, next_frame: int
) -> Path:
    """Write ``sim_checkpoint`` (from ``Simulation.checkpoint()``) with the run loop's place:
    ``frames`` written so far, ``next_frame`` the index of the next frame time."""
    path = checkpoint_path(run_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": _FORMAT,
        "time": sim_checkpoint["time"],
        "steps": sim_checkpoint["steps"],
        "params": sim_checkpoint["params"],
        "frames": frames,
        "next_frame": next_frame,
    }
    arrays = {name: sim_checkpoint[name] for name in _ARRAYS}
    # the solver's carried arrays (APIC's affine matrices) as solver_<name>
    arrays.update({_SOLVER + k: v for k, v in sim_checkpoint.get("solver", {}).items()})
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        # time travels in the JSON as repr-exact text and as a float64 for numpy readers
        np.savez(f, meta=np.array(json.dumps(meta)), time=np.float64(meta["time"]), **arrays)
    return path


def read_checkpoint(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint of ``run_dir``: the simulation's checkpoint dict plus ``frames`` and
    ``next_frame``. ``FileNotFoundError`` when there is none, ``ValueError`` when it is not
    a checkpoint this version can read."""
    path = checkpoint_path(run_dir)
    if not path.is_file():
        raise FileNotFoundError(
            f"no checkpoint {str(path)!r}: the run was not started with --checkpoint-every, "
            f"or stopped before its first checkpoint"
        )
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {name: data[name] for name in _ARRAYS}
            carried = {k[len(_SOLVER) :]: data[k] for k in data.files if k.startswith(_SOLVER)}
    except (OSError, KeyError, ValueError, RecursionError) as exc:
        raise ValueError(f"{str(path)!r} is not a readable checkpoint: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise ValueError(
            f"{str(path)!r} has checkpoint format {found!r}; this version reads format {_FORMAT}"
        )
    for key, ok in _META_CHECKS.items():
        if not ok(meta.get(key)):
            raise ValueError(f"{str(path)!r} is not a readable checkpoint: bad or no {key!r}")
    return {**meta, **arrays, "solver": carried}


def _whole(x: Any, low: int) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= low


# the types the resumed run relies on
_META_CHECKS = {
    "time": lambda x: isinstance(x, int | float) and not isinstance(x, bool) and 0 <= x < math.inf,
    "steps": lambda x: _whole(x, 0),
    "params": lambda x: isinstance(x, dict),
    "frames": lambda x: _whole(x, 0),
    "next_frame": lambda x: _whole(x, 0),
}
