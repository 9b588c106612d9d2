"""From a parsed scene file's tables to a checked :class:`~.model.Scene`
(:func:`scene_from_dict`): every key known, every number in range, every region inside the
domain; and the limits that keep a bad scene from overflowing before it is checked.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..params import PARAM_SPECS, as_number, short_repr, unknown_key_message
from .model import _AXES, FluidRegion, Obstacle, Scene, SceneError, _param_value

MAX_COORDINATE = 1e6
"""m: the largest coordinate of a box, region or obstacle (a scene of 50 million particles
at the largest smoothing length spans a few kilometres; sizes past this overflow products)."""
MIN_LENGTH = 1e-6
"""m: the smallest box side or radius (a thousandth of the smallest spacing the smoothing
length's range allows; below it volumes underflow)."""
MAX_REGION_SPEED = 5e5
"""m/s: the fastest a fluid region may start, half the highest ``max_speed``."""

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
