"""The scene model: a scene as given (:class:`Scene`, its :class:`FluidRegion` and
:class:`Obstacle` tables), what it resolves to (:class:`Resolved`), the scene-level keys
(:data:`SCENE_SPECS`) and :class:`SceneError`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import tomli_w

from ..params import (
    PARAM_SPECS,
    FluidParams,
    ParamError,
    ParamSpec,
    short_repr,
    unknown_key_message,
    validate_value,
)


class SceneError(ValueError):
    """A scene file or override that cannot be accepted; the message names the key."""


# Scene-level keys, declared like the parameters so that the CLI and the docs table know them.
SCENE_SPECS: dict[str, ParamSpec] = {
    "particles": ParamSpec(
        name="particles",
        kind="int",
        unit="",
        group="scene",
        live=False,
        default=20000,
        low=1,
        high=50_000_000,
        help="Approximate number of fluid particles; the spacing is derived from it.",
    ),
    "seed": ParamSpec(
        name="seed",
        kind="int",
        unit="",
        group="scene",
        live=False,
        default=0,
        low=0,
        high=2**32 - 1,
        help="Seed of the random fill ('random' regions); the same seed gives the same run.",
    ),
}
_AXES = ("x", "y", "z")


@dataclass(frozen=True)
class FluidRegion:
    """One region filled with fluid at the start: a box (``lo``, ``hi``) or a sphere
    (``center``, ``radius``), filled on a cubic ``lattice`` or at ``random``."""

    shape: str
    lo: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hi: tuple[float, float, float] = (0.0, 0.0, 0.0)
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0
    fill: str = "lattice"
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def volume(self) -> float:
        """Volume of the region, m^3."""
        if self.shape == "box":
            return float(np.prod(np.subtract(self.hi, self.lo)))
        return 4.0 / 3.0 * math.pi * self.radius**3

    def to_dict(self) -> dict[str, Any]:
        """The region as it would be written in a scene file."""
        d: dict[str, Any] = {"shape": self.shape}
        if self.shape == "box":
            d["lo"], d["hi"] = list(self.lo), list(self.hi)
        else:
            d["center"], d["radius"] = list(self.center), self.radius
        d["fill"] = self.fill
        if any(self.velocity):
            d["velocity"] = list(self.velocity)
        return d


@dataclass(frozen=True)
class Obstacle:
    """A static solid the fluid flows around: a box (``lo``, ``hi``) or a sphere
    (``center``, ``radius``). The accurate solver samples it as boundary particles."""

    shape: str
    lo: tuple[float, float, float] = (0.0, 0.0, 0.0)
    hi: tuple[float, float, float] = (0.0, 0.0, 0.0)
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0

    def signed_distance(self, pts: np.ndarray) -> np.ndarray:
        """Distance of points (N, 3) from the solid's surface: negative inside."""
        if self.shape == "sphere":
            return np.linalg.norm(pts - np.array(self.center), axis=1) - self.radius
        c = 0.5 * (np.array(self.lo) + np.array(self.hi))
        half = 0.5 * (np.array(self.hi) - np.array(self.lo))
        q = np.abs(pts - c) - half
        outside = np.linalg.norm(np.clip(q, 0.0, None), axis=1)
        return outside + np.minimum(q.max(axis=1), 0.0)

    def to_dict(self) -> dict[str, Any]:
        """The obstacle as it would be written in a scene file."""
        if self.shape == "box":
            return {"shape": "box", "lo": list(self.lo), "hi": list(self.hi)}
        return {"shape": "sphere", "center": list(self.center), "radius": self.radius}


@dataclass(frozen=True)
class Scene:
    """A scene as given (file plus overrides): nothing derived is stored here."""

    name: str
    description: str
    domain_lo: tuple[float, float, float]
    domain_hi: tuple[float, float, float]
    regions: tuple[FluidRegion, ...]
    particles: int = 20000
    seed: int = 0
    params: dict[str, Any] = field(default_factory=dict)
    """Parameter values the scene sets; the rest take their defaults or derived values."""
    obstacles: tuple[Obstacle, ...] = ()
    periodic: tuple[bool, bool, bool] = (False, False, False)
    """Axes along which the box wraps around (no walls there)."""
    source: str = ""
    """Where the scene came from: 'builtin:NAME' or a file path."""

    def with_overrides(self, **overrides: Any) -> Scene:
        """A copy with scene keys (``particles``, ``seed``) and parameters overridden, each
        validated; raises :class:`SceneError` naming the key."""
        top: dict[str, Any] = {}
        params = dict(self.params)
        for key, value in overrides.items():
            if key in SCENE_SPECS:
                top[key] = _scene_value(key, value)
            elif key in PARAM_SPECS:
                params[key] = _param_value(key, value)
            else:
                known = [*SCENE_SPECS, *PARAM_SPECS]
                raise SceneError(unknown_key_message(key, known, "scene key or parameter"))
        return dataclasses.replace(self, params=params, **top)

    def to_dict(self) -> dict[str, Any]:
        """The scene as a scene file's tables (what ``to_toml`` writes)."""
        params = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.params.items()}
        return {
            "name": self.name,
            "description": self.description,
            "particles": self.particles,
            "seed": self.seed,
            "domain": self._domain_dict(),
            "fluid": [r.to_dict() for r in self.regions],
            **({"obstacle": [o.to_dict() for o in self.obstacles]} if self.obstacles else {}),
            "params": params,
        }

    def _domain_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"lo": list(self.domain_lo), "hi": list(self.domain_hi)}
        if any(self.periodic):
            d["periodic"] = [a for a, p in zip(_AXES, self.periodic, strict=True) if p]
        return d

    def to_toml(self, derived: dict[str, Any] | None = None) -> str:
        """The scene as TOML; ``derived`` values go to a ``[derived]`` table, for the record
        (the loader ignores it, so the file reruns the same scene at any ``particles``)."""
        d = self.to_dict()
        if derived:
            d["derived"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in derived.items()}
        head = f"# Hybrid Fluid scene {self.name!r} ({self.source or 'built in code'})\n"
        return head + tomli_w.dumps(d)


def _scene_value(key: str, value: Any) -> Any:
    spec = SCENE_SPECS[key]
    if isinstance(value, str):
        raise SceneError(
            f"{key} = {short_repr(value)}: expected a whole number, not a string (write "
            f"{key} = {value.strip() or 'N'} without quotes), {spec.range_text()}"
        )
    if isinstance(value, bool) or not isinstance(value, int):
        raise SceneError(
            f"{key} = {short_repr(value)}: expected a whole number, {spec.range_text()}"
        )
    if not (spec.low <= value <= spec.high):
        raise SceneError(f"{key} = {short_repr(value)} is out of range: {spec.range_text()}")
    return value


def _param_value(key: str, value: Any) -> Any:
    try:
        return validate_value(key, value)
    except ParamError as exc:
        raise SceneError(str(exc)) from None


@dataclass(frozen=True)
class Resolved:
    """What a scene resolves to: initial particles, their spacing, concrete parameters."""

    positions: np.ndarray
    """(N, 3) float64, m."""
    velocities: np.ndarray
    """(N, 3) float64, m/s."""
    spacing: float
    """Initial particle spacing, m: (fluid volume / particles)^(1/3)."""
    params: FluidParams
    derived: dict[str, Any]
    """The values that were derived (not set by the scene), by name."""
    boundary: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(M, 3) float64: the boundary particles of the walls and obstacles (solver
    'accurate' with boundary 'particles'; empty otherwise), m."""
