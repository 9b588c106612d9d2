"""Surface meshes of particle frames, reconstructed with splashsurf, for rendering as water.

A particle frame is turned into a closed triangle mesh by `splashsurf
<https://github.com/InteractiveComputerGraphics/splashsurf>`_ (through its Python bindings,
``pysplashsurf``): an SPH "colour field" of the particles is sampled on a marching-cubes grid
and its iso-surface is extracted, then optionally smoothed with the weighted Laplacian
smoothing of Löschner, Böttcher, Jeske & Bender, "Weighted Laplacian Smoothing for Surface
Reconstruction of Particle-based Fluids" (VMV 2023), which removes the per-particle bumps
without shrinking the fluid.

Layout in a run folder::

    run_dir/
        surface/frame_000000.obj   one mesh per frame (or .ply), see :func:`surface_path`

Every mesh file is written through :mod:`hybridfluid.io.atomic`, so an interrupted export
leaves whole meshes only (plus at worst a ``.*.tmp`` file that readers ignore).

pysplashsurf and meshio are imported only when a mesh is reconstructed or written, so that
importing this module stays light and works without the optional surface dependencies.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from hybridfluid.io.atomic import atomic_path
from hybridfluid.io.frames import Frame, frame_name, read_frame, scene_spacing

__all__ = [
    "MESH_SUFFIXES",
    "SURFACE_DIR",
    "SURFACE_OPTION_RANGES",
    "MeshSize",
    "SurfaceOptions",
    "options_for_run",
    "reconstruct",
    "surface_frame",
    "surface_path",
    "write_mesh",
]

#: Sub-folder of a run folder holding the surface meshes.
SURFACE_DIR = "surface"
#: File suffixes :func:`write_mesh` understands, with the meshio format of each.
MESH_SUFFIXES = (".obj", ".ply")
_MESHIO_FORMATS = {".obj": "obj", ".ply": "ply"}

#: Allowed range of each numeric :class:`SurfaceOptions` field: (low, high, unit), both ends
#: included; ``None`` for no bound. particle_radius must be strictly positive (checked apart).
SURFACE_OPTION_RANGES: dict[str, tuple[float | None, float | None, str]] = {
    "particle_radius": (None, None, "m"),
    "smoothing_length": (1.0, 10.0, "x particle_radius"),
    "cube_size": (0.1, 2.0, "x particle_radius"),
    "iso_surface_threshold": (0.05, 0.95, "colour-field value, 1 inside the fluid"),
    "smoothing_iterations": (0, 500, "iterations, 0 = off"),
}

# splashsurf's particle mass is rest_density * (4/3) pi r^3, and the colour field divides it by
# the particle's own SPH density again (m / rho_j), so this value cancels: it never changes the
# mesh. It is passed only because the binding asks for one.
_REST_DENSITY = 1000.0
# Normalisation of splashsurf's smoothing weights; 13 is its documented default.
_SMOOTHING_WEIGHTS_NORMALIZATION = 13.0


def _range_text(name: str) -> str:
    """The allowed range of option ``name`` in words, e.g. ``0.1 <= cube_size <= 2.0``."""
    if name == "particle_radius":
        return "particle_radius > 0 (m, finite)"
    low, high, unit = SURFACE_OPTION_RANGES[name]
    return f"{low} <= {name} <= {high} ({unit})"


@dataclass(frozen=True)
class SurfaceOptions:
    """The knobs of a splashsurf reconstruction; validated on construction.

    Lengths other than ``particle_radius`` are in multiples of the particle radius, as in
    splashsurf's CLI (``-r``, ``-l``, ``-c``, ``-t``). The defaults are splashsurf's
    recommended settings (``-l=2.0 -c=0.5 -t=0.6``, weighted smoothing with 25 iterations and
    mesh cleanup). A bad value raises ``ValueError`` (``TypeError`` for a wrong type) naming
    the option and its allowed range (:data:`SURFACE_OPTION_RANGES`).

    Attributes:
        particle_radius: radius of one particle, m: half the initial particle spacing of a
            Hybrid Fluid run (:func:`options_for_run` reads it from the run). Every other
            length scales with it; raising it fattens the fluid and merges nearby drops.
        smoothing_length: splashsurf's kernel smoothing length, in particle radii; its cubic
            spline kernel reaches out to twice this. The default 2.0 gives a support of four
            radii, which is exactly Hybrid Fluid's own kernel support ``h`` (twice the
            spacing). Raising it blurs the surface: rounder, blobbier, slightly bigger drops,
            fine splashes merged; below about 1.5 a lattice at spacing 2 r falls apart into
            one blob per particle.
        cube_size: edge of a marching-cubes cell, in particle radii. Raising it makes a
            coarser mesh, much faster (triangle count ~ 1 / cube_size^2); splashsurf advises
            0.5 to 0.75 and warns of artefacts (particles as rhomboids) above 1.0.
        iso_surface_threshold: colour-field value of the surface (about 1 inside the fluid,
            0 far outside). Raising it pulls the surface inwards: a thinner fluid that loses
            volume and thin sheets; lowering it inflates the fluid. splashsurf advises 0.6
            to 0.7.
        smoothing_iterations: iterations of splashsurf's weighted Laplacian smoothing of the
            mesh (with marching-cubes cleanup, which splashsurf requires alongside it to avoid
            artefacts); 0 turns both off. Raising it smooths away more of the particle
            bumps; the weights keep splashes and volume, but very many iterations still
            over-smooth. Cheap: it costs a fraction of the reconstruction.
        multi_threading: let splashsurf use all cores (Rayon threads; ``RAYON_NUM_THREADS``
            in the environment caps them, read once per process). False runs on one thread.
    """

    particle_radius: float
    smoothing_length: float = 2.0
    cube_size: float = 0.5
    iso_surface_threshold: float = 0.6
    smoothing_iterations: int = 25
    multi_threading: bool = True

    def __post_init__(self) -> None:
        """Check every field; coerce whole numbers to float where a float is meant."""
        for name in ("particle_radius", "smoothing_length", "cube_size", "iso_surface_threshold"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(
                value, (int, float, np.integer, np.floating)
            ):
                raise TypeError(
                    f"SurfaceOptions: {name} = {value!r} must be a number: {_range_text(name)}"
                )
            value = float(value)
            if name == "particle_radius":
                ok = math.isfinite(value) and value > 0.0
            else:
                low, high, _ = SURFACE_OPTION_RANGES[name]
                ok = math.isfinite(value) and low <= value <= high
            if not ok:
                raise ValueError(
                    f"SurfaceOptions: {name} = {value!r} is out of range: {_range_text(name)}"
                )
            # frozen: object.__setattr__ is the documented way to normalise in __post_init__.
            object.__setattr__(self, name, value)

        iters = self.smoothing_iterations
        if isinstance(iters, bool) or not isinstance(iters, (int, np.integer)):
            raise TypeError(
                f"SurfaceOptions: smoothing_iterations = {iters!r} must be a whole number: "
                f"{_range_text('smoothing_iterations')}"
            )
        low, high, _ = SURFACE_OPTION_RANGES["smoothing_iterations"]
        if not low <= int(iters) <= high:
            raise ValueError(
                f"SurfaceOptions: smoothing_iterations = {iters!r} is out of range: "
                f"{_range_text('smoothing_iterations')}"
            )
        object.__setattr__(self, "smoothing_iterations", int(iters))

        if not isinstance(self.multi_threading, (bool, np.bool_)):
            raise TypeError(
                f"SurfaceOptions: multi_threading = {self.multi_threading!r} must be True or False"
            )
        object.__setattr__(self, "multi_threading", bool(self.multi_threading))


def options_for_run(run_dir: str | os.PathLike[str], **overrides: Any) -> SurfaceOptions:
    """:class:`SurfaceOptions` for the frames of a run folder, the particle radius from its scene.

    The radius is half the initial particle spacing, read from ``run_dir/scene.toml``: its
    ``[derived]`` table's ``particle_spacing`` / 2 when present, else ``smoothing_length`` / 4
    (the smoothing length is derived as twice the spacing), taken from ``[derived]`` or, when
    the scene set it, ``[params]`` (a scene that set its own smoothing length may not follow
    the factor 4; the spacing is preferred for that reason). ``overrides`` are any other
    :class:`SurfaceOptions` fields (``particle_radius`` too, which then skips the lookup).

    Raises ``FileNotFoundError`` when ``scene.toml`` is missing, ``ValueError`` when it holds
    neither value, ``TypeError`` for an unknown option name.
    """
    known = {f.name for f in fields(SurfaceOptions)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise TypeError(
            f"options_for_run: unknown surface option(s) {unknown}; known: {sorted(known)}"
        )
    if "particle_radius" in overrides:
        return SurfaceOptions(**overrides)
    return SurfaceOptions(particle_radius=_run_particle_radius(Path(run_dir)), **overrides)


def _run_particle_radius(run_dir: Path) -> float:
    """Half the initial particle spacing of the run in ``run_dir`` (see options_for_run)."""
    scene_path = run_dir / "scene.toml"
    if not scene_path.is_file():
        raise FileNotFoundError(
            f"no {str(scene_path)!r}: {str(run_dir)!r} is not a run folder (hybridfluid run "
            "--out DIR writes scene.toml); give particle_radius explicitly instead"
        )
    try:
        with open(scene_path, "rb") as f:
            scene = tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{scene_path}: not readable as TOML: {exc}") from None
    except RecursionError:  # tomllib parses nested arrays recursively
        raise ValueError(f"{scene_path}: not readable as TOML: nested too deeply") from None
    except OSError as exc:
        raise ValueError(f"{scene_path}: cannot be read: {exc.strerror or exc}") from None
    try:
        return scene_spacing(scene, repr(str(scene_path))) / 2.0
    except ValueError as exc:
        raise ValueError(f"{exc}; give particle_radius explicitly instead") from None


def _import_pysplashsurf() -> Any:
    """Import pysplashsurf, or say how to install it."""
    try:
        import pysplashsurf
    except ImportError as exc:
        raise ImportError(
            "surface reconstruction needs pysplashsurf: pip install 'hybridfluid[surface]' "
            "(or pip install pysplashsurf)"
        ) from exc
    return pysplashsurf


def _check_positions(x: Any) -> np.ndarray:
    """Return ``x`` as a C-contiguous float32/float64 (N, 3) array, N >= 1, all finite."""
    arr = np.asarray(x)
    if arr.dtype not in (np.float32, np.float64):
        if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
            raise TypeError(f"reconstruct: positions x must be real numbers, got {arr.dtype}")
        arr = arr.astype(np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"reconstruct: positions x must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError("reconstruct: positions x is empty (0 particles): nothing to mesh")
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"reconstruct: positions x have non-finite values (NaN or inf) at {bad.size} "
            f"particle(s), first at particle {int(bad[0])} (x[{int(bad[0])}] = {arr[bad[0]]})"
        )
    # C order is required, not a nicety: pysplashsurf 0.14.1 reads a Fortran-ordered array's
    # buffer as if it were C-ordered and meshes scrambled positions without a word (it raises
    # for other strided arrays). Frames come back Fortran-ordered (x is the transpose of the
    # solver's (3, N) state), so this copy is what makes them mesh correctly.
    return np.ascontiguousarray(arr)


def reconstruct(x: np.ndarray, options: SurfaceOptions) -> tuple[np.ndarray, np.ndarray]:
    """Reconstruct the surface mesh of particles at ``x``; return (vertices, triangles).

    ``x`` has shape (N, 3), float32 or float64 (other real dtypes are converted to float64);
    the mesh is computed in that precision and ``vertices`` (V, 3) comes back in it.
    ``triangles`` (T, 3) is int64, indices into ``vertices``, counter-clockwise seen from
    outside (outward normals). The mesh of a closed blob of fluid is watertight.

    Density convention (splashsurf's, cubic spline kernel ``W`` with support
    ``2 * smoothing_length * r``): each particle gets the mass ``m = rho0 (4/3) pi r^3`` and the
    SPH density ``rho_i = sum_j m W(x_i - x_j)``; the surface is the level set
    ``c(x) = sum_j (m / rho_j) W(x - x_j) = iso_surface_threshold`` of the colour field ``c``,
    about 1 inside the fluid. ``m`` cancels in ``m / rho_j``, so the rest density ``rho0``
    (fixed at 1000 kg/m^3 here) and the simulation's own densities and masses play no part:
    the mesh depends on the positions and the options only.

    splashsurf multithreads (Rayon, over subdomains of the grid) unless
    ``options.multi_threading`` is False, and its vertex order may differ between calls (hash
    maps, threads); the geometry does not. Raises ``ValueError`` for empty input or any
    non-finite position, naming the first bad particle.
    """
    if not isinstance(options, SurfaceOptions):
        raise TypeError(
            f"reconstruct: options must be a SurfaceOptions, got {type(options).__name__}"
        )
    positions = _check_positions(x)
    pysplashsurf = _import_pysplashsurf()
    smoothing = options.smoothing_iterations > 0
    mesh_with_data, _ = pysplashsurf.reconstruction_pipeline(
        positions,
        particle_radius=options.particle_radius,
        rest_density=_REST_DENSITY,
        smoothing_length=options.smoothing_length,
        cube_size=options.cube_size,
        iso_surface_threshold=options.iso_surface_threshold,
        multi_threading=options.multi_threading,
        subdomain_grid=True,
        # splashsurf's advice: smoothing without cleanup (or barnacle decimation) leaves
        # artefacts; cleanup also removes the marching cubes' sliver triangles.
        mesh_cleanup=smoothing,
        mesh_smoothing_iters=options.smoothing_iterations if smoothing else None,
        mesh_smoothing_weights=True,
        mesh_smoothing_weights_normalization=_SMOOTHING_WEIGHTS_NORMALIZATION,
    )
    mesh = mesh_with_data.mesh
    # Copies: the arrays then belong to numpy alone, not to the binding's mesh object.
    vertices = np.array(mesh.vertices, copy=True).reshape(-1, 3)
    triangles = np.array(mesh.triangles, dtype=np.int64, copy=True).reshape(-1, 3)
    return vertices, triangles


def _check_mesh(vertices: Any, triangles: Any) -> tuple[np.ndarray, np.ndarray]:
    """Return the mesh as float (V, 3) and int (T, 3) arrays with indices in [0, V)."""
    v = np.asarray(vertices)
    t = np.asarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or not np.issubdtype(v.dtype, np.floating):
        raise ValueError(
            f"write_mesh: vertices must be a float array of shape (V, 3), got {v.dtype} {v.shape}"
        )
    if not np.isfinite(v).all():
        raise ValueError("write_mesh: vertices have non-finite values (NaN or inf)")
    if t.ndim != 2 or t.shape[1] != 3 or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(
            f"write_mesh: triangles must be an integer array of shape (T, 3), got "
            f"{t.dtype} {t.shape}"
        )
    if t.size and (t.min() < 0 or t.max() >= v.shape[0]):
        raise ValueError(
            f"write_mesh: triangle indices must lie in [0, {v.shape[0]}) (the vertex count), "
            f"got {int(t.min())} to {int(t.max())}"
        )
    if v.shape[0] > np.iinfo(np.int32).max:
        raise ValueError(f"write_mesh: {v.shape[0]} vertices are more than OBJ/PLY readers take")
    # int32: PLY has no 64-bit integer type (meshio would cast with a warning).
    return v, t.astype(np.int32)


def _mesh_format(path: Path) -> str:
    """The meshio format for ``path``'s suffix; ``ValueError`` listing the allowed ones."""
    fmt = _MESHIO_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(
            f"write_mesh: cannot write {str(path)!r}: unknown suffix {path.suffix!r}; "
            f"allowed: {', '.join(MESH_SUFFIXES)}"
        )
    return fmt


def write_mesh(path: str | os.PathLike[str], vertices: np.ndarray, triangles: np.ndarray) -> None:
    """Write a triangle mesh to ``path``, atomically; the format follows the suffix.

    ``.obj`` (Wavefront, text) or ``.ply`` (binary little-endian PLY, float vertices in their
    own precision and int32 indices), either case; both written by meshio. Any other suffix,
    a malformed mesh or an index out of range raises ``ValueError`` before anything is
    written. The folder must exist.
    """
    path = Path(path)
    fmt = _mesh_format(path)
    v, t = _check_mesh(vertices, triangles)
    # Lazy: meshio is a heavy import and only needed when meshes are written.
    import meshio

    mesh = meshio.Mesh(points=v, cells=[("triangle", t)])
    with atomic_path(path) as tmp:
        # The temporary name ends in .tmp, so the format must be named.
        if fmt == "ply":
            meshio.write(tmp, mesh, file_format="ply", binary=True)
        else:
            meshio.write(tmp, mesh, file_format=fmt)


def surface_path(run_dir: str | os.PathLike[str], index: int, *, suffix: str = ".obj") -> Path:
    """Where the mesh of frame ``index`` of a run goes: ``run_dir/surface/frame_NNNNNN.obj``."""
    if suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"unknown mesh suffix {suffix!r}; allowed: {', '.join(MESH_SUFFIXES)}")
    return Path(run_dir) / SURFACE_DIR / f"{frame_name(index)}{suffix.lower()}"


class MeshSize(NamedTuple):
    """Size of a written mesh."""

    vertices: int
    triangles: int


def surface_frame(
    frame: Frame | str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    options: SurfaceOptions,
) -> MeshSize:
    """Reconstruct one frame's surface and write it to ``out_path`` (.obj or .ply), atomically.

    ``frame`` is a :class:`~hybridfluid.io.Frame` or the path of a ``frame_NNNNNN.npz``.
    The folder of ``out_path`` is created when missing; an existing file is overwritten
    (skipping finished frames is the caller's choice). The suffix is checked before the
    (costly) reconstruction. Returns the mesh's vertex and triangle counts.
    """
    out_path = Path(out_path)
    _mesh_format(out_path)
    if not isinstance(frame, Frame):
        frame = read_frame(frame)
    vertices, triangles = reconstruct(frame.x, options)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    write_mesh(out_path, vertices, triangles)
    return MeshSize(vertices=int(vertices.shape[0]), triangles=int(triangles.shape[0]))
