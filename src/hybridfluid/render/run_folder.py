"""A run folder as the renderer reads it: its box, particle spacing, frame rate, frames,
obstacles and periodic axes (:func:`load_run`)."""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hybridfluid.io.frames import FRAMES_DIR, frame_files, scene_spacing
from hybridfluid.viewer.protocol import obstacle_info

from .options import RenderError


@dataclass(frozen=True)
class RunInfo:
    """What the renderer needs of a run folder.

    Attributes:
        run_dir: the folder.
        frames: the finished frames as (index, path), sorted by index.
        lo, hi: the domain's corners, m.
        spacing: initial particle spacing, m (the drawn spheres' diameter, as in the viewer).
        fps: the run's frame rate from manifest.json; None when it recorded none.
        identity: what changes when the run is made again (for the options record).
        obstacles: the scene's ``[[obstacle]]`` solids as the viewer's scene event carries
            them (:func:`hybridfluid.viewer.protocol.obstacle_info`).
        periodic: whether the box wraps around along x, y, z (``[domain] periodic``).
    """

    run_dir: Path
    frames: list[tuple[int, Path]]
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    spacing: float
    fps: float | None
    identity: dict[str, Any]
    obstacles: tuple[dict[str, Any], ...] = ()
    periodic: tuple[bool, bool, bool] = (False, False, False)

    @property
    def centre(self) -> np.ndarray:
        """The domain's centre, m."""
        return 0.5 * (np.array(self.lo) + np.array(self.hi))


def load_run(run_dir: str | os.PathLike[str]) -> RunInfo:
    """Read a run folder's domain, spacing, frame rate and frame list; RenderError when it
    is not a run folder or has no frames."""
    folder = Path(run_dir)
    if not folder.is_dir():
        raise RenderError(f"RUN_DIR {str(folder)!r}: no such folder")
    scene_path = folder / "scene.toml"
    if not scene_path.is_file() or not (folder / FRAMES_DIR).is_dir():
        raise RenderError(
            f"RUN_DIR {str(folder)!r} is not a run folder: it needs scene.toml and "
            f"{FRAMES_DIR}/ (hybridfluid run SCENE --out DIR writes them)"
        )
    try:
        scene_text = scene_path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise RenderError(
            f"RUN_DIR {str(folder)!r}: scene.toml is not a UTF-8 text file ({exc.reason} at "
            f"byte {exc.start})"
        ) from None
    try:
        scene = tomllib.loads(scene_text)
        lo = tuple(float(c) for c in scene["domain"]["lo"])
        hi = tuple(float(c) for c in scene["domain"]["hi"])
    except RecursionError:
        raise RenderError(
            f"RUN_DIR {str(folder)!r}: scene.toml is not valid TOML (nested too deeply)"
        ) from None
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError, OverflowError) as exc:
        raise RenderError(
            f"RUN_DIR {str(folder)!r}: scene.toml has no readable [domain] lo/hi ({exc})"
        ) from exc
    if len(lo) != 3 or len(hi) != 3 or not all(b > a for a, b in zip(lo, hi, strict=True)):
        raise RenderError(f"RUN_DIR {str(folder)!r}: scene.toml's domain {lo}..{hi} is not a box")
    try:
        spacing = scene_spacing(scene, "scene.toml")  # the spheres' size
    except ValueError as exc:
        raise RenderError(f"RUN_DIR {str(folder)!r}: {exc}") from None
    obstacles, periodic = _solids(scene, folder)
    manifest: dict[str, Any] = {}
    manifest_path = folder / "manifest.json"
    if manifest_path.is_file():
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise RenderError(
                f"RUN_DIR {str(folder)!r}: manifest.json is not JSON ({exc})"
            ) from exc
    fps = manifest.get("fps")
    fps = float(fps) if isinstance(fps, (int, float)) and fps > 0 else None
    frames = frame_files(folder)
    if not frames:
        raise RenderError(
            f"RUN_DIR {str(folder)!r} has no frames yet ({FRAMES_DIR}/frame_NNNNNN.npz)"
        )
    identity = {
        "run_dir": str(folder.resolve()),
        "started_at": manifest.get("started_at"),
        "scene_sha256": hashlib.sha256(scene_text.encode("utf-8")).hexdigest(),
    }
    return RunInfo(folder, frames, lo, hi, float(spacing), fps, identity, obstacles, periodic)


def _solids(
    scene: dict[str, Any], folder: Path
) -> tuple[tuple[dict[str, Any], ...], tuple[bool, bool, bool]]:
    """A run's scene.toml's obstacles (drawn as the viewer draws them) and periodic axes."""
    raw = scene.get("obstacle", [])
    axes = scene["domain"].get("periodic", [])
    try:
        if not isinstance(raw, list):
            raise ValueError("obstacle: expected [[obstacle]] tables")
        obstacles = tuple(obstacle_info(raw))
        if not isinstance(axes, list) or not set(axes) <= {"x", "y", "z"}:
            raise ValueError(f"domain.periodic = {axes!r}: expected axes from 'x', 'y', 'z'")
    except ValueError as exc:
        raise RenderError(f"RUN_DIR {str(folder)!r}: scene.toml: {exc}") from None
    periodic = tuple(a in axes for a in ("x", "y", "z"))
    return obstacles, periodic  # type: ignore[return-value]
