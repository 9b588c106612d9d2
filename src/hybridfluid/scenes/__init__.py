"""Scenes: declarative TOML files, and the pure function that turns one into particles.

A scene file has top-level keys (``name``, ``description``, ``particles``, ``seed``), a
``[domain]`` table (the box, and its ``periodic`` axes), one or more ``[[fluid]]`` regions,
any number of ``[[obstacle]]`` solids (boxes and spheres) and a ``[params]`` table of
:mod:`hybridfluid.params` values. Unknown keys are errors that name the key. Derived values
(particle spacing, smoothing length, mass, sound speed, ...) are computed by
:func:`resolve` and never written back into the scene; a run records them under
``[derived]``, which the loader accepts and ignores.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from ..kernels import lattice_kernel_sum
from ..params import (
    PARAM_SPECS,
    FluidParams,
    ParamError,
    ParamSpec,
    unknown_key_message,
    validate_value,
)

__all__ = [
    "SCENE_SPECS",
    "FluidRegion",
    "Obstacle",
    "Resolved",
    "Scene",
    "SceneError",
    "builtin_scene_names",
    "density_kernel",
    "load_scene",
    "resolve",
]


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
_TOP_KEYS = (
    "name",
    "description",
    "particles",
    "seed",
    "domain",
    "fluid",
    "obstacle",
    "params",
    "derived",
)
_REGION_KEYS = ("shape", "lo", "hi", "center", "radius", "fill", "velocity")
_OBSTACLE_KEYS = ("shape", "lo", "hi", "center", "radius")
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
        try:
            value = int(value)
        except ValueError:
            raise SceneError(f"{key} = {value!r}: expected a whole number") from None
    if isinstance(value, bool) or not isinstance(value, int):
        raise SceneError(f"{key} = {value!r}: expected a whole number, {spec.range_text()}")
    if not (spec.low <= value <= spec.high):
        raise SceneError(f"{key} = {value!r} is out of range: {spec.range_text()}")
    return value


def _param_value(key: str, value: Any) -> Any:
    try:
        return validate_value(key, value)
    except ParamError as exc:
        raise SceneError(str(exc)) from None


def _vec3(where: str, value: Any) -> tuple[float, float, float]:
    if (
        not isinstance(value, list | tuple)
        or len(value) != 3
        or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in value)
        or not all(math.isfinite(c) for c in value)
    ):
        raise SceneError(f"{where} = {value!r}: expected three numbers [x, y, z] in metres")
    return (float(value[0]), float(value[1]), float(value[2]))


def _box_corners(where: str, raw: dict) -> tuple[tuple, tuple]:
    """The ``lo``, ``hi`` of a box table, checked (present, three numbers, lo < hi)."""
    for key in ("lo", "hi"):
        if key not in raw:
            raise SceneError(f"{where}: a box needs {key} = [x, y, z]")
    b_lo, b_hi = _vec3(f"{where}.lo", raw["lo"]), _vec3(f"{where}.hi", raw["hi"])
    if not np.all(np.less(b_lo, b_hi)):
        raise SceneError(f"{where}: lo {list(b_lo)} must be below hi {list(b_hi)} on every axis")
    return b_lo, b_hi


def _sphere_of(where: str, raw: dict) -> tuple[tuple, float]:
    """The ``center``, ``radius`` of a sphere table, checked."""
    if "center" not in raw or "radius" not in raw:
        raise SceneError(f"{where}: a sphere needs center = [x, y, z] and radius")
    center = _vec3(f"{where}.center", raw["center"])
    radius = raw["radius"]
    if isinstance(radius, bool) or not isinstance(radius, int | float) or not radius > 0:
        raise SceneError(f"{where}.radius = {radius!r}: expected a number > 0 (m)")
    return center, float(radius)


def _region(i: int, raw: Any, lo: np.ndarray, hi: np.ndarray) -> FluidRegion:
    where = f"fluid[{i}]"
    if not isinstance(raw, dict):
        raise SceneError(f"{where}: expected a table with shape = 'box' or 'sphere'")
    for key in raw:
        if key not in _REGION_KEYS:
            raise SceneError(unknown_key_message(key, _REGION_KEYS, f"key in {where}:"))
    shape = raw.get("shape")
    if shape not in ("box", "sphere"):
        raise SceneError(f"{where}.shape = {shape!r}: expected 'box' or 'sphere'")
    fill = raw.get("fill", "lattice")
    if fill not in ("lattice", "random"):
        raise SceneError(f"{where}.fill = {fill!r}: expected 'lattice' or 'random'")
    velocity = _vec3(f"{where}.velocity", raw.get("velocity", [0.0, 0.0, 0.0]))
    if shape == "box":
        r_lo, r_hi = _box_corners(where, raw)
        if np.any(np.less(r_lo, lo)) or np.any(np.greater(r_hi, hi)):
            raise SceneError(
                f"{where}: box {list(r_lo)}..{list(r_hi)} is not inside the domain "
                f"{lo.tolist()}..{hi.tolist()}"
            )
        return FluidRegion(shape="box", lo=r_lo, hi=r_hi, fill=fill, velocity=velocity)
    center, radius = _sphere_of(where, raw)
    if np.any(np.subtract(center, radius) < lo) or np.any(np.add(center, radius) > hi):
        raise SceneError(
            f"{where}: the sphere is not inside the domain {lo.tolist()}..{hi.tolist()}"
        )
    return FluidRegion(shape="sphere", center=center, radius=radius, fill=fill, velocity=velocity)


def _obstacle(i: int, raw: Any, lo: np.ndarray, hi: np.ndarray) -> Obstacle:
    where = f"obstacle[{i}]"
    if not isinstance(raw, dict):
        raise SceneError(f"{where}: expected a table with shape = 'box' or 'sphere'")
    for key in raw:
        if key not in _OBSTACLE_KEYS:
            raise SceneError(unknown_key_message(key, _OBSTACLE_KEYS, f"key in {where}:"))
    shape = raw.get("shape")
    if shape == "box":
        o_lo, o_hi = _box_corners(where, raw)
        if np.any(np.less_equal(o_hi, lo)) or np.any(np.greater_equal(o_lo, hi)):
            raise SceneError(
                f"{where}: box {list(o_lo)}..{list(o_hi)} lies outside the domain "
                f"{lo.tolist()}..{hi.tolist()}"
            )
        return Obstacle(shape="box", lo=o_lo, hi=o_hi)
    if shape == "sphere":
        center, radius = _sphere_of(where, raw)
        if np.any(np.less(center, lo)) or np.any(np.greater(center, hi)):
            raise SceneError(
                f"{where}: the sphere's centre {list(center)} is outside the domain "
                f"{lo.tolist()}..{hi.tolist()}"
            )
        return Obstacle(shape="sphere", center=center, radius=radius)
    raise SceneError(f"{where}.shape = {shape!r}: expected 'box' or 'sphere'")


def _periodic(raw: Any) -> tuple[bool, bool, bool]:
    if not isinstance(raw, list) or not all(a in _AXES for a in raw) or len(set(raw)) < len(raw):
        raise SceneError(
            f"domain.periodic = {raw!r}: expected a list of distinct axes from 'x', 'y', 'z'"
        )
    return tuple(a in raw for a in _AXES)


def scene_from_dict(data: dict[str, Any], *, source: str = "") -> Scene:
    """Build and validate a :class:`Scene` from a parsed scene file."""
    for key in data:
        if key not in _TOP_KEYS:
            raise SceneError(unknown_key_message(key, _TOP_KEYS, "top-level key"))
    name = data.get("name", Path(source).stem if source else "scene")
    if not isinstance(name, str):
        raise SceneError(f"name = {name!r}: expected a string")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise SceneError(f"description = {description!r}: expected a string")
    dom = data.get("domain")
    if not isinstance(dom, dict) or "hi" not in dom:
        raise SceneError("[domain] is missing: give the box as lo = [x, y, z] and hi = [x, y, z]")
    for key in dom:
        if key not in ("lo", "hi", "periodic"):
            raise SceneError(unknown_key_message(key, ("lo", "hi", "periodic"), "key in [domain]:"))
    periodic = _periodic(dom.get("periodic", []))
    lo = np.array(_vec3("domain.lo", dom.get("lo", [0.0, 0.0, 0.0])))
    hi = np.array(_vec3("domain.hi", dom["hi"]))
    if not np.all(lo < hi):
        raise SceneError(f"domain: lo {lo.tolist()} must be below hi {hi.tolist()} on every axis")
    raw_regions = data.get("fluid")
    if not isinstance(raw_regions, list) or not raw_regions:
        raise SceneError("no [[fluid]] region: a scene needs at least one")
    regions = tuple(_region(i, r, lo, hi) for i, r in enumerate(raw_regions))
    raw_obstacles = data.get("obstacle", [])
    if not isinstance(raw_obstacles, list):
        raise SceneError("obstacle: expected [[obstacle]] tables")
    obstacles = tuple(_obstacle(i, o, lo, hi) for i, o in enumerate(raw_obstacles))
    raw_params = data.get("params", {})
    if not isinstance(raw_params, dict):
        raise SceneError("[params] must be a table of parameter = value")
    params = {}
    for key, value in raw_params.items():
        if key not in PARAM_SPECS:
            raise SceneError(unknown_key_message(key, list(PARAM_SPECS), "parameter in [params]:"))
        params[key] = _param_value(key, value)
    scene = Scene(
        name=name,
        description=description,
        domain_lo=tuple(lo),
        domain_hi=tuple(hi),
        regions=regions,
        params=params,
        obstacles=obstacles,
        periodic=periodic,
        source=source,
    )
    return scene.with_overrides(**{k: data[k] for k in ("particles", "seed") if k in data})


def builtin_scene_names() -> list[str]:
    """Names of the scenes shipped with the package."""
    folder = resources.files(__package__)
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scene(name_or_path: str | Path, **overrides: Any) -> Scene:
    """A built-in scene by name (see :func:`builtin_scene_names`) or a scene file by path,
    with ``overrides`` (``particles=N``, ``seed=S`` or any parameter) applied.

    Raises :class:`SceneError` for an unknown scene, a bad file or a bad override; the
    message names the key and the allowed values.
    """
    text_name = str(name_or_path)
    path = Path(text_name)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise SceneError(f"scene file {text_name!r} not found")
        text, source = path.read_text(encoding="utf-8"), str(path)
    elif text_name in builtin_scene_names():
        text = resources.files(__package__).joinpath(f"{text_name}.toml").read_text("utf-8")
        source = f"builtin:{text_name}"
    else:
        names = builtin_scene_names()
        raise SceneError(
            unknown_key_message(text_name, names, "scene")
            + " A scene file is given by its path (ending .toml)."
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML: {exc}") from None
    try:
        scene = scene_from_dict(data, source=source)
        return scene.with_overrides(**overrides)
    except SceneError as exc:
        raise SceneError(f"{source}: {exc}") from None


# --- resolution: the pure function from a scene to particles and concrete parameters ----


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


def _axis_coords(a: float, b: float, s: float, layers: int = 0) -> np.ndarray:
    """The lattice coordinates of one axis: [a, b] cut into cells of about s, ``layers``
    more beyond each end. The spacing is stretched (by at most half a spacing over the box)
    so that the lattice fills [a, b] exactly: a box flush with a wall then starts and ends
    half a spacing from it, instead of crowding the last layer against the wall."""
    n = max(1, int(round((b - a) / s)))
    return a + (np.arange(-layers, n + layers) + 0.5) * (b - a) / n


def _lattice_box(lo, hi, s: float, layers=(0, 0, 0)) -> np.ndarray:
    """(N, 3) points of the box's stretched lattice (:func:`_axis_coords`), continued
    ``layers[a]`` layers beyond both ends of axis a."""
    axes = [_axis_coords(lo[a], hi[a], s, layers[a]) for a in range(3)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=1)


def _fill_region(r: FluidRegion, s: float, count: int, rng: np.random.Generator) -> np.ndarray:
    if r.shape == "box":
        lo, hi = np.array(r.lo), np.array(r.hi)
        if r.fill == "random":
            return lo + rng.random((count, 3)) * (hi - lo)
        return _lattice_box(lo, hi, s)
    c = np.array(r.center)
    if r.fill == "random":
        # uniform in the ball: direction from a normal draw, radius ~ u^(1/3)
        d = rng.normal(size=(count, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return c + d * (r.radius * rng.random((count, 1)) ** (1.0 / 3.0))
    n = int(math.ceil(r.radius / s))
    # an odd count per axis puts a lattice point on the centre, spacing exactly s
    pts = _lattice_box(c - (n + 0.5) * s, c + (n + 0.5) * s, s)
    return pts[np.linalg.norm(pts - c, axis=1) <= r.radius]


def _fibonacci_sphere(center: np.ndarray, r: float, s: float) -> np.ndarray:
    """About 4 pi r^2 / s^2 points spread evenly over a sphere (the Fibonacci lattice)."""
    n = max(1, int(round(4.0 * math.pi * r * r / (s * s))))
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    rho = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return center + r * np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


def boundary_particles(scene: Scene, s: float, h: float) -> np.ndarray:
    """The boundary particles of a scene's walls and obstacles, (M, 3) m.

    Walls: the box's lattice of spacing ~``s`` continued ceil(h/s) layers beyond each wall
    that is not periodic (edges and corners filled), so that a fluid particle at a wall
    finds a full neighbourhood. Obstacles: the solid's outer shell of the same depth,
    boxes on their own stretched lattice, spheres as concentric Fibonacci shells at
    depths s/2, 3s/2, ... below the surface (a cubic lattice cut by a sphere is a
    staircase). Points inside an obstacle but outside the box, or inside another
    obstacle's shell twice, are kept once.
    """
    layers = int(math.ceil(h / s))
    lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
    pts = _lattice_box(lo, hi, s, [0 if p else layers for p in scene.periodic])
    outside = np.zeros(len(pts), dtype=bool)
    for a in range(3):
        if not scene.periodic[a]:
            outside |= (pts[:, a] < lo[a]) | (pts[:, a] > hi[a])
    chunks = [pts[outside]]
    depth = layers * s
    for ob in scene.obstacles:
        if ob.shape == "box":
            cand = _lattice_box(ob.lo, ob.hi, s)
            cand = cand[ob.signed_distance(cand) >= -depth]
        else:
            c = np.array(ob.center)
            shells = [
                _fibonacci_sphere(c, ob.radius - (k + 0.5) * s, s)
                for k in range(layers)
                if ob.radius - (k + 0.5) * s > 0.25 * s
            ]
            cand = np.concatenate(shells) if shells else c[None, :]
        inside = np.all((cand >= lo) & (cand <= hi), axis=1)
        chunks.append(cand[inside])
    return np.concatenate(chunks)


def _check_geometry(scene: Scene, params: dict[str, Any]) -> None:
    """Obstacles and periodic axes need the accurate solver's boundary particles."""
    wants = []
    if scene.obstacles:
        wants.append("obstacles")
    if any(scene.periodic):
        wants.append("periodic axes")
    if not wants:
        return
    what = " and ".join(wants)
    if params["solver"] != "accurate":
        raise SceneError(
            f"scene {scene.name!r} has {what}: they need solver = 'accurate' (boundary "
            f"particles), not {params['solver']!r}"
        )
    if scene.obstacles and params["boundary"] != "particles":
        raise SceneError(
            f"scene {scene.name!r} has obstacles: they need boundary = 'particles', not "
            f"{params['boundary']!r}"
        )


def density_kernel(solver: str) -> str:
    """The kernel a solver sums density with, as :func:`~hybridfluid.kernels.lattice_kernel_sum`
    names it: 'wendland' for the accurate solver, 'poly6' (the deck's) for the others."""
    return "wendland" if solver == "accurate" else "poly6"


def resolve(scene: Scene) -> Resolved:
    """Particles and concrete parameters of a scene: a pure function of the scene."""
    volume = sum(r.volume for r in scene.regions)
    nominal = (volume / scene.particles) ** (1.0 / 3.0)
    rng = np.random.default_rng(scene.seed)
    chunks, vels = [], []
    for r in scene.regions:
        count = max(1, int(round(scene.particles * r.volume / volume)))
        pts = _fill_region(r, nominal, count, rng)
        chunks.append(pts)
        vels.append(np.broadcast_to(np.array(r.velocity), pts.shape))
    positions = np.concatenate(chunks)
    velocities = np.concatenate(vels).astype(np.float64)
    if len(positions) == 0:
        raise SceneError(f"scene {scene.name!r}: the fluid regions hold no particle")
    # the spacing of the particles actually placed (rounding the lattice counts moves it a
    # little off the nominal one): the fluid's volume per particle, to the 1/3
    s = (volume / len(positions)) ** (1.0 / 3.0)
    lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
    # keep lattice points that sit exactly on a wall inside the box
    positions = np.clip(positions, lo + 1e-6 * s, hi - 1e-6 * s)
    # no fluid inside an obstacle, nor closer than half a spacing to its surface
    keep = np.ones(len(positions), dtype=bool)
    for ob in scene.obstacles:
        keep &= ob.signed_distance(positions) >= 0.5 * s
    positions, velocities = positions[keep], velocities[keep]
    if len(positions) == 0:
        raise SceneError(f"scene {scene.name!r}: the obstacles fill every fluid region")

    given = scene.params
    defaults = {name: spec.default for name, spec in PARAM_SPECS.items() if not spec.derived}
    values = {**defaults, **given}
    derived: dict[str, Any] = {}

    def derive(name: str, value: Any) -> None:
        if name not in given:
            values[name] = value
            derived[name] = value

    _check_geometry(scene, values)
    accurate = values["solver"] == "accurate"
    g = float(np.linalg.norm(values["gravity"]))
    fluid_top = float(positions[:, 1].max() + 0.5 * s - lo[1])
    derive("smoothing_length", (3.0 if accurate else 2.0) * s)
    h = values["smoothing_length"]
    kernel = density_kernel(values["solver"])
    derive("particle_mass", values["rest_density"] / lattice_kernel_sum(s, h, kernel))
    derive("sound_speed", max(10.0 * math.sqrt(2.0 * g * fluid_top), 1.0))
    derive("pointer_radius", 4.0 * h)
    box_height = float(hi[1] - lo[1])
    derive("max_speed", max(100.0 * math.sqrt(2.0 * g * box_height), 20.0 * values["sound_speed"]))
    clean = {k: _param_value(k, v) for k, v in values.items()}
    derived_clean = {k: clean[k] for k in derived}
    derived_clean["particle_spacing"] = s
    boundary = (
        boundary_particles(scene, s, h)
        if accurate and values["boundary"] == "particles"
        else np.zeros((0, 3))
    )
    return Resolved(
        positions=positions,
        velocities=velocities,
        spacing=s,
        params=FluidParams(**clean),
        derived=derived_clean,
        boundary=boundary,
    )
