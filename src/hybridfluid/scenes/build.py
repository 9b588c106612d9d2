"""The particles of a scene: fluid regions filled on a lattice or at random, the boundary
particles of the walls and obstacles, and how many of each they place (for the memory
estimate, before anything is allocated).
"""

from __future__ import annotations

import math

import numpy as np

from .model import FluidRegion, Scene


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
