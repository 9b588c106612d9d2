"""Scenes: declarative TOML files, and the pure function that turns one into particles.

A scene file has top-level keys (``name``, ``description``, ``particles``, ``seed``), a
``[domain]`` table (the box, and its ``periodic`` axes), one or more ``[[fluid]]`` regions,
any number of ``[[obstacle]]`` solids (boxes and spheres) and a ``[params]`` table of
:mod:`hybridfluid.params` values. Unknown keys are errors that name the key. Derived values
(particle spacing, smoothing length, mass, sound speed, ...) are computed by
:func:`resolve` and never written back into the scene; a run records them under
``[derived]``, which the loader accepts and ignores.

A scene name without a path separator and without the ``.toml`` suffix is always a built-in
scene (a file or folder of that name in the working directory does not shadow it: a
:class:`SceneNameWarning` says it exists); anything else is a file path.

Limits that keep a bad scene from exhausting memory or overflowing before it is checked:
coordinates within +-:data:`MAX_COORDINATE` m, lengths of at least :data:`MIN_LENGTH` m,
region speeds up to :data:`MAX_REGION_SPEED` m/s, ``smoothing_length`` within
:data:`H_OVER_SPACING` of the particle spacing (checked before the lattice sums), scene
files up to :data:`MAX_SCENE_FILE_BYTES`; and :func:`resolve` estimates the memory a scene
needs (:func:`estimate_memory`: fluid and boundary particles, grid cells) and refuses one
above :func:`memory_limit` (half the physical memory; the environment variable
``HYBRIDFLUID_MAX_MEMORY_GB`` sets another limit) before it allocates anything.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import stat
import tomllib
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from ..grid import make_grid
from ..kernels import lattice_kernel_sum
from ..params import (
    PARAM_SPECS,
    FluidParams,
    ParamError,
    ParamSpec,
    as_number,
    short_repr,
    unknown_key_message,
    validate_value,
)

__all__ = [
    "H_OVER_SPACING",
    "MAX_COORDINATE",
    "MAX_REGION_SPEED",
    "MEMORY_LIMIT_VARIABLE",
    "MIN_LENGTH",
    "SCENE_SPECS",
    "FluidRegion",
    "MemoryEstimate",
    "Obstacle",
    "Resolved",
    "Scene",
    "SceneError",
    "SceneNameWarning",
    "builtin_scene_names",
    "density_kernel",
    "estimate_memory",
    "h_over_spacing_problem",
    "load_scene",
    "memory_limit",
    "resolve",
]


class SceneError(ValueError):
    """A scene file or override that cannot be accepted; the message names the key."""


class SceneNameWarning(UserWarning):
    """A built-in scene was asked for by a name that is also a file or folder in the working
    directory: the built-in scene is loaded (``./NAME`` names the file)."""


MAX_COORDINATE = 1e6
"""m: the largest coordinate of a box, region or obstacle (a scene of 50 million particles
at the largest smoothing length spans a few kilometres; sizes past this overflow products)."""
MIN_LENGTH = 1e-6
"""m: the smallest box side or radius (a thousandth of the smallest spacing the smoothing
length's range allows; below it volumes underflow)."""
MAX_REGION_SPEED = 5e5
"""m/s: the fastest a fluid region may start, half the highest ``max_speed``."""
MAX_SCENE_FILE_BYTES = 10 * 2**20
"""A scene file is a few kilobytes of TOML; a larger one is not read into memory."""
H_OVER_SPACING = (1.2, 5.0)
"""The smoothing lengths that work, in particle spacings (below, a particle has almost no
neighbours; above, the neighbour count and the cost explode): checked here before the
lattice sums, whose lattice grows as (h / spacing)^3, and by ``Simulation.set_params`` for a
live change (:func:`h_over_spacing_problem`)."""
MEMORY_LIMIT_VARIABLE = "HYBRIDFLUID_MAX_MEMORY_GB"
"""The environment variable that sets the memory limit of a scene, GiB."""
MEMORY_FRACTION = 0.5
"""The default memory limit: this fraction of the machine's physical memory (the rest for
the system, the browser of the viewer, the frames being written)."""
DEFAULT_MEMORY_LIMIT_GB = 8.0
"""The limit where the physical memory cannot be read (no os.sysconf)."""
# Bytes a particle or a grid cell takes once a simulation runs (measured, with margin: 250
# to 460 B per fluid particle for the numba backend in f32 and f64, PBF's extra buffers
# included; boundary particles keep position, velocity, pressure, cell and sort scratch).
FLUID_PARTICLE_BYTES = 512
BOUNDARY_PARTICLE_BYTES = 256
CELL_BYTES = 16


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


def _vec3(
    where: str, value: Any, *, limit: float = MAX_COORDINATE, unit: str = "m"
) -> tuple[float, float, float]:
    """Three finite numbers, each within +-``limit``."""
    xyz = tuple(as_number(c) for c in value) if isinstance(value, list | tuple) else ()
    if len(xyz) != 3 or None in xyz:
        raise SceneError(
            f"{where} = {short_repr(value)}: expected three numbers [x, y, z] ({unit})"
        )
    if not all(math.isfinite(c) and abs(c) <= limit for c in xyz):
        raise SceneError(
            f"{where} = {short_repr(value)} is out of range: each number from {-limit:g} to "
            f"{limit:g} {unit}"
        )
    return xyz


def _length(where: str, value: Any) -> float:
    """A length from MIN_LENGTH to MAX_COORDINATE, m."""
    x = as_number(value)
    if x is None or not (MIN_LENGTH <= x <= MAX_COORDINATE):
        raise SceneError(
            f"{where} = {short_repr(value)}: expected a length from {MIN_LENGTH:g} to "
            f"{MAX_COORDINATE:g} m"
        )
    return x


def _check_sides(where: str, lo: Any, hi: Any) -> None:
    """lo below hi by at least MIN_LENGTH on every axis."""
    for a, axis in enumerate(_AXES):
        if not hi[a] - lo[a] >= MIN_LENGTH:
            side = hi[a] - lo[a]
            raise SceneError(
                f"{where}: lo {list(lo)} .. hi {list(hi)} is {side:.3g} m along {axis}: lo "
                f"must be below hi by at least {MIN_LENGTH:g} m on every axis"
            )


def _box_corners(where: str, raw: dict) -> tuple[tuple, tuple]:
    """The ``lo``, ``hi`` of a box table, checked (present, three numbers, lo < hi)."""
    for key in ("lo", "hi"):
        if key not in raw:
            raise SceneError(f"{where}: a box needs {key} = [x, y, z]")
    b_lo, b_hi = _vec3(f"{where}.lo", raw["lo"]), _vec3(f"{where}.hi", raw["hi"])
    _check_sides(where, b_lo, b_hi)
    return b_lo, b_hi


def _sphere_of(where: str, raw: dict) -> tuple[tuple, float]:
    """The ``center``, ``radius`` of a sphere table, checked."""
    if "center" not in raw or "radius" not in raw:
        raise SceneError(f"{where}: a sphere needs center = [x, y, z] and radius")
    center = _vec3(f"{where}.center", raw["center"])
    return center, _length(f"{where}.radius", raw["radius"])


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
    velocity = _vec3(
        f"{where}.velocity",
        raw.get("velocity", [0.0, 0.0, 0.0]),
        limit=MAX_REGION_SPEED,
        unit="m/s",
    )
    speed = math.sqrt(sum(c * c for c in velocity))
    if speed > MAX_REGION_SPEED:
        raise SceneError(
            f"{where}.velocity = {short_repr(raw['velocity'])} ({speed:.3g} m/s) is out of range: "
            f"at most {MAX_REGION_SPEED:g} m/s (half the highest max_speed)"
        )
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
    _check_sides("domain", lo.tolist(), hi.tolist())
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

    A string without a path separator and without the ``.toml`` suffix is a built-in name,
    always: a file or folder of that name in the working directory does not replace the
    built-in scene (a :class:`SceneNameWarning` says it is there; ``./NAME`` loads the
    file). Anything else, and any :class:`~pathlib.Path`, is a scene file.

    Raises :class:`SceneError` for an unknown scene, a bad file or a bad override; the
    message names the file, the key and the allowed values.
    """
    if isinstance(name_or_path, str) and _is_builtin_name(name_or_path):
        text, source = _builtin_text(name_or_path)
    else:
        text, source = _read_scene_file(Path(name_or_path))
    data = _parse_toml(text, source)
    try:
        scene = scene_from_dict(data, source=source)
        return scene.with_overrides(**overrides)
    except SceneError as exc:
        raise SceneError(f"{source}: {exc}") from None


def _is_builtin_name(text: str) -> bool:
    """No path separator and no ``.toml`` suffix: the name of a built-in scene."""
    separators = {"/", os.sep, os.altsep} - {None}
    return not any(sep in text for sep in separators) and not text.lower().endswith(".toml")


def _exists_here(name: str) -> str | None:
    """'file' or 'folder' where ``./name`` exists, else None."""
    try:
        path = Path(name)
        return "folder" if path.is_dir() else "file" if path.exists() else None
    except (OSError, ValueError):  # a name the file system cannot hold
        return None


def _builtin_text(name: str) -> tuple[str, str]:
    """The TOML text and source of the built-in scene ``name``; SceneError listing the
    built-in names for another name."""
    names = builtin_scene_names()
    here = _exists_here(name)
    if name not in names:
        how = (
            f" ./{name} is a {here} here: write ./{name} for a scene file."
            if here == "file"
            else " A scene file is given by its path (ending .toml, or with a folder: ./NAME)."
        )
        raise SceneError(unknown_key_message(name, names, "scene") + how)
    if here == "file":
        warnings.warn(
            f"./{name} exists; {name!r} is the built-in scene; write ./{name} to use the file",
            SceneNameWarning,
            stacklevel=3,
        )
    elif here == "folder":
        warnings.warn(
            f"./{name} (a folder) exists; {name!r} is the built-in scene",
            SceneNameWarning,
            stacklevel=3,
        )
    text = resources.files(__package__).joinpath(f"{name}.toml").read_text("utf-8")
    return text, f"builtin:{name}"


def _read_scene_file(path: Path) -> tuple[str, str]:
    """The text and source of a scene file, read as UTF-8; SceneError naming the file."""
    shown = str(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise SceneError(f"scene file {shown!r} not found") from None
    except (OSError, ValueError) as exc:
        raise SceneError(f"scene file {shown!r}: {getattr(exc, 'strerror', None) or exc}") from None
    if stat.S_ISDIR(info.st_mode):
        raise SceneError(f"scene file {shown!r} is a folder, not a file")
    if not stat.S_ISREG(info.st_mode):
        raise SceneError(f"scene file {shown!r} is not a regular file")
    if info.st_size > MAX_SCENE_FILE_BYTES:
        raise SceneError(
            f"scene file {shown!r} is {info.st_size:,} bytes; a scene file is at most "
            f"{MAX_SCENE_FILE_BYTES // 2**20} MiB of TOML"
        )
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SceneError(f"scene file {shown!r} cannot be read: {exc.strerror or exc}") from None
    try:
        return raw.decode("utf-8"), shown
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise SceneError(
            f"{shown}: not a UTF-8 text file (byte 0x{raw[exc.start]:02x} on line {line}); "
            f"save the scene as UTF-8"
        ) from None


_AT_LINE = re.compile(r"\s*\(at line (\d+), column \d+\)$")
_AT_END = re.compile(r"\s*\(at end of document\)$")
_TWICE = re.compile(r"^Cannot declare \((.*)\) twice$")


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    """The parsed scene; SceneError naming the file, the line and, where a key or table is
    given twice, its name."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML: {_toml_problem(str(exc), text)}") from None
    except RecursionError:  # tomllib parses nested arrays and tables recursively
        raise SceneError(
            f"{source}: not valid as a scene: arrays or tables nested too deeply (a scene "
            f"nests a few levels)"
        ) from None


def _toml_problem(message: str, text: str) -> str:
    """tomllib's message, with the key or table it is about and the line's text: its
    'Cannot overwrite a value (at line 15, column 16)' names neither."""
    lines = text.splitlines()
    at = _AT_LINE.search(message)
    if at:
        n = int(at.group(1))
    elif _AT_END.search(message):
        n = max((i + 1 for i, line in enumerate(lines) if line.strip()), default=1)
    else:
        return message
    what = (_AT_LINE.sub("", message) if at else _AT_END.sub("", message)).strip()
    line = lines[n - 1].strip() if 0 < n <= len(lines) else ""
    shown = line if len(line) <= 60 else line[:57] + "..."
    twice = _TWICE.match(what)
    if twice:
        table = ".".join(part.strip().strip("'\"") for part in twice.group(1).split(",") if part)
        return f"the table [{table}] is declared twice (line {n}: {shown!r})"
    if what == "Cannot overwrite a value" and "=" in line:
        key = line.split("=", 1)[0].strip()
        return f"the key {key!r} is given twice (line {n}: {shown!r})"
    return f"{what} (line {n}: {shown!r})" if at else f"{what} (at the end of the file)"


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


def _axis_count(a: float, b: float, s: float) -> int:
    """The number of lattice points :func:`_axis_coords` puts in [a, b]."""
    return max(1, int(round((b - a) / s)))


_SLAB_POINTS = 1 << 18
"""Points per slab of :func:`_lattice_box` with ``keep`` (about 20 MB of scratch at a time)."""


def _lattice_box(lo, hi, s: float, layers=(0, 0, 0), keep=None) -> np.ndarray:
    """(N, 3) points of the box's stretched lattice (:func:`_axis_coords`), continued
    ``layers[a]`` layers beyond both ends of axis a; with ``keep`` (points (M, 3) -> bool
    (M,)), only the points it keeps, built a slab of the first axis at a time: the same
    points in the same order, without the whole lattice in memory (the walls' layers of a
    large box are a thin shell of its lattice)."""
    axes = [_axis_coords(lo[a], hi[a], s, layers[a]) for a in range(3)]
    if keep is None:
        grid = np.meshgrid(*axes, indexing="ij")
        return np.stack([g.ravel() for g in grid], axis=1)
    per_slab = max(1, _SLAB_POINTS // (len(axes[1]) * len(axes[2])))
    chunks = [np.zeros((0, 3))]
    for first in range(0, len(axes[0]), per_slab):
        grid = np.meshgrid(axes[0][first : first + per_slab], axes[1], axes[2], indexing="ij")
        pts = np.stack([g.ravel() for g in grid], axis=1)
        chunks.append(pts[keep(pts)])
    return np.concatenate(chunks)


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


def _wall_layers(lo, hi, s: float, layers: int, periodic) -> np.ndarray:
    """The points of the box's lattice continued ``layers`` layers beyond each wall that is
    not periodic, less the box's own: the same points in the same order as the full
    lattice less its interior, built a slab of x at a time (a slab inside the box holds
    only the ring of the (y, z) plane beyond the walls), so that a large box's walls do not
    need its whole lattice in memory."""
    axes = [_axis_coords(lo[a], hi[a], s, 0 if periodic[a] else layers) for a in range(3)]
    gy, gz = np.meshgrid(axes[1], axes[2], indexing="ij")
    yz = np.stack([gy.ravel(), gz.ravel()], axis=1)
    ring = np.zeros(len(yz), dtype=bool)
    for a in (1, 2):
        if not periodic[a]:
            ring |= (yz[:, a - 1] < lo[a]) | (yz[:, a - 1] > hi[a])
    ring_yz = yz[ring]
    chunks = [np.zeros((0, 3))]
    for x in axes[0]:
        plane = yz if not periodic[0] and (x < lo[0] or x > hi[0]) else ring_yz
        chunks.append(np.column_stack([np.full(len(plane), x), plane]))
    return np.concatenate(chunks)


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
    chunks = [_wall_layers(lo, hi, s, layers, scene.periodic)]
    depth = layers * s
    for ob in scene.obstacles:
        if ob.shape == "box":
            cand = _lattice_box(
                ob.lo, ob.hi, s, keep=lambda p, ob=ob: ob.signed_distance(p) >= -depth
            )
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


@dataclass(frozen=True)
class MemoryEstimate:
    """The memory a scene needs once it runs, by part (counts, and bytes in all)."""

    fluid: int
    """Fluid particles placed."""
    boundary: int
    """Boundary particles (solver 'accurate' with boundary 'particles'; else 0)."""
    cells: int
    """Cells of the neighbour grids."""

    @property
    def bytes(self) -> int:
        """The estimate, bytes."""
        return (
            self.fluid * FLUID_PARTICLE_BYTES
            + self.boundary * BOUNDARY_PARTICLE_BYTES
            + self.cells * CELL_BYTES
        )

    def parts_text(self) -> str:
        """'2,000 fluid particles, 28.5 million boundary particles, 67.1 million grid cells'."""
        parts = [f"{_count_text(self.fluid)} fluid particles"]
        if self.boundary:
            parts.append(f"{_count_text(self.boundary)} boundary particles")
        parts.append(f"{_count_text(self.cells)} grid cells")
        return ", ".join(parts)


def _count_text(n: int) -> str:
    if n < 10**6:
        return f"{n:,}"
    if n < 10**12:
        return f"{n / 1e6:.3g} million" if n < 10**9 else f"{n / 1e9:.3g} billion"
    return f"{float(n):.3g}"


def _fluid_count(r: FluidRegion, s: float, count: int) -> int:
    """How many particles :func:`_fill_region` places in a region (for a lattice sphere,
    about: its volume in lattice cells)."""
    if r.fill == "random":
        return count
    if r.shape == "box":
        return math.prod(_axis_count(r.lo[a], r.hi[a], s) for a in range(3))
    return max(1, round(4.0 / 3.0 * math.pi * (r.radius / s) ** 3))


def _boundary_count(scene: Scene, s: float, h: float) -> int:
    """About how many particles :func:`boundary_particles` gives (the walls' exactly)."""
    layers = int(math.ceil(h / s))
    n = [_axis_count(scene.domain_lo[a], scene.domain_hi[a], s) for a in range(3)]
    walls = math.prod(
        n[a] + (0 if scene.periodic[a] else 2 * layers) for a in range(3)
    ) - math.prod(n)
    count = walls
    for ob in scene.obstacles:
        if ob.shape == "box":
            m = [_axis_count(ob.lo[a], ob.hi[a], s) for a in range(3)]
            count += math.prod(m) - math.prod(max(0, k - 2 * layers) for k in m)
        else:
            radii = [ob.radius - (k + 0.5) * s for k in range(layers)]
            shells = [max(1, round(4.0 * math.pi * r * r / (s * s))) for r in radii if r > 0.25 * s]
            count += sum(shells) or 1
    return count


def estimate_memory(scene: Scene, spacing: float, h: float, fluid: int) -> MemoryEstimate:
    """The memory ``scene`` needs at particle spacing ``spacing`` and smoothing length
    ``h`` with ``fluid`` particles placed: its particles and the cells of its neighbour
    grid (for the accurate solver: cells h/2 wide reaching h beyond the walls, for fluid and
    boundary particles each), each at the bytes it takes in a running simulation."""
    params = {**{k: s.default for k, s in PARAM_SPECS.items() if not s.derived}, **scene.params}
    accurate = params["solver"] == "accurate"
    lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
    if accurate:
        cells = 2 * make_grid(lo - h, hi + h, 0.5 * h).n_cells
    else:
        cells = make_grid(lo, hi, h).n_cells
    boundary = (
        _boundary_count(scene, spacing, h) if accurate and params["boundary"] == "particles" else 0
    )
    return MemoryEstimate(fluid=fluid, boundary=boundary, cells=cells)


def memory_limit() -> tuple[float, str]:
    """The most memory a scene may need, bytes, and where the limit comes from: the
    environment variable HYBRIDFLUID_MAX_MEMORY_GB (GiB), else half the physical memory."""
    text = os.environ.get(MEMORY_LIMIT_VARIABLE, "").strip()
    if text:  # set and not empty
        try:
            gib = float(text)
        except ValueError:
            gib = math.nan
        if not (math.isfinite(gib) and gib > 0):
            raise SceneError(
                f"{MEMORY_LIMIT_VARIABLE} = {short_repr(text)}: expected a number of GiB > 0 (the "
                f"most memory a scene may need)"
            )
        return gib * 2**30, f"set by {MEMORY_LIMIT_VARIABLE}"
    try:
        physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        physical = -1
    if physical <= 0:
        return (
            DEFAULT_MEMORY_LIMIT_GB * 2**30,
            f"the default; set {MEMORY_LIMIT_VARIABLE} to change it",
        )
    return MEMORY_FRACTION * physical, (
        f"half of this machine's {physical / 2**30:.3g} GiB; set {MEMORY_LIMIT_VARIABLE} to "
        f"change it"
    )


def _check_memory(where: str, estimate: MemoryEstimate) -> None:
    limit, why = memory_limit()
    if estimate.bytes > limit:
        raise SceneError(
            f"{where}: this scene needs about {estimate.bytes / 2**30:.3g} GiB of memory "
            f"({estimate.parts_text()}); the limit is {limit / 2**30:.3g} GiB ({why}). "
            f"Fewer particles, a smaller domain or a larger smoothing length need less"
        )


def h_over_spacing_problem(h: float, s: float, margin: float = 1.0) -> str | None:
    """What is wrong with a smoothing length ``h`` at particle spacing ``s`` (outside
    H_OVER_SPACING, widened by ``margin``), or None: the one check of the loader (before a
    lattice sum of (2 h/s + 1)^3 points is built) and of ``Simulation.set_params``."""
    lo, hi = H_OVER_SPACING
    ratio = h / s
    if lo / margin <= ratio <= hi * margin:
        return None
    return (
        f"smoothing_length = {h:.4g} m is {ratio:.3g} x the particle spacing {s:.4g} m; it "
        f"must be {lo:g} to {hi:g} x the spacing ({lo * s:.4g} to {hi * s:.4g} m)"
    )


def _check_h_over_spacing(where: str, h: float, s: float, margin: float = 1.0) -> None:
    problem = h_over_spacing_problem(h, s, margin)
    if problem is not None:
        raise SceneError(f"{where}: {problem}")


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


def _check_region_speeds(where: str, scene: Scene, max_speed: float, derived: bool) -> None:
    """A region faster than half of max_speed would stop the run as a blow-up at its first
    step (the simulation refuses it, as a max_speed too low): name the region's velocity."""
    for i, r in enumerate(scene.regions):
        speed = math.sqrt(sum(c * c for c in r.velocity))
        if 2.0 * speed > max_speed:
            how = "derived" if derived else "given"
            raise SceneError(
                f"{where}: fluid[{i}].velocity = {list(r.velocity)} ({speed:.4g} m/s) is "
                f"faster than half of max_speed = {max_speed:.4g} m/s ({how}): the run would "
                f"stop as a blow-up; lower the velocity or set max_speed >= {2.0 * speed:.4g}"
            )


def density_kernel(solver: str) -> str:
    """The kernel a solver sums density with, as :func:`~hybridfluid.kernels.lattice_kernel_sum`
    names it: 'wendland' for the accurate solver, 'poly6' (the deck's) for the others."""
    return "wendland" if solver == "accurate" else "poly6"


def resolve(scene: Scene) -> Resolved:
    """Particles and concrete parameters of a scene: a pure function of the scene.

    Before anything is allocated, the smoothing length is checked against the spacing
    (:data:`H_OVER_SPACING`) and the memory the scene needs against :func:`memory_limit`;
    either raises :class:`SceneError` with the numbers."""
    where = scene.source or f"scene {scene.name!r}"
    volume = sum(r.volume for r in scene.regions)
    if not (math.isfinite(volume) and volume > 0):  # the loader's limits keep it finite
        raise SceneError(f"{where}: the fluid regions' volume is {volume:g} m^3")
    nominal = (volume / scene.particles) ** (1.0 / 3.0)
    counts = [max(1, int(round(scene.particles * r.volume / volume))) for r in scene.regions]
    given = scene.params
    defaults = {name: spec.default for name, spec in PARAM_SPECS.items() if not spec.derived}
    values = {**defaults, **given}
    _check_geometry(scene, values)
    accurate = values["solver"] == "accurate"

    # sizes first: the particles, the smoothing length, the memory; then the arrays
    placed = sum(_fluid_count(r, nominal, c) for r, c in zip(scene.regions, counts, strict=True))
    s_about = (volume / placed) ** (1.0 / 3.0)
    h_about = given.get("smoothing_length", (3.0 if accurate else 2.0) * s_about)
    exact = all(r.shape == "box" or r.fill == "random" for r in scene.regions)
    _check_h_over_spacing(where, h_about, s_about, 1.0 if exact else 1.1)
    _check_memory(where, estimate_memory(scene, s_about, h_about, placed))

    rng = np.random.default_rng(scene.seed)
    chunks, vels = [], []
    for r, count in zip(scene.regions, counts, strict=True):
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

    derived: dict[str, Any] = {}

    def derive(name: str, value: Any) -> None:
        if name not in given:
            values[name] = value
            derived[name] = value

    g = float(np.linalg.norm(values["gravity"]))
    fluid_top = float(positions[:, 1].max() + 0.5 * s - lo[1])
    derive("smoothing_length", (3.0 if accurate else 2.0) * s)
    h = values["smoothing_length"]
    _check_h_over_spacing(where, h, s)
    kernel = density_kernel(values["solver"])
    derive("particle_mass", values["rest_density"] / lattice_kernel_sum(s, h, kernel))
    derive("sound_speed", max(10.0 * math.sqrt(2.0 * g * fluid_top), 1.0))
    derive("pointer_radius", 4.0 * h)
    box_height = float(hi[1] - lo[1])
    derive("max_speed", max(100.0 * math.sqrt(2.0 * g * box_height), 20.0 * values["sound_speed"]))
    _check_region_speeds(where, scene, values["max_speed"], "max_speed" in derived)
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
