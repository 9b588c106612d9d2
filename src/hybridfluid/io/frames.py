"""Particle frames of a run: written one file per frame, read back as :class:`Frame` objects.

Layout of a run folder::

    run_dir/
        frames/frame_000000.npz   keys time, x, v, rho, p (the authoritative data)
        frames/frame_000001.npz
        vtk/frame_000000.vtu      the same frame for ParaView (optional)
        vtk/run.pvd               ParaView collection of the finished .vtu files with their times

Every file goes through :mod:`hybridfluid.io.atomic`, and a frame is written in the order
``.vtu``, ``.npz``, ``run.pvd``. A frame is *finished* once its ``.npz`` exists; a run killed
at any instant thus leaves whole files only, every finished frame has its ``.vtu`` (when VTK is
on), and ``run.pvd`` lists only ``.vtu`` files that exist.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np

from hybridfluid.io.atomic import atomic_path, is_tmp_name
from hybridfluid.io.vtk import write_pvd, write_vtu
from hybridfluid.params import PARAM_SPECS
from hybridfluid.solver import SOLVERS

__all__ = [
    "FRAMES_DIR",
    "PVD_NAME",
    "VTK_DIR",
    "Frame",
    "FrameWriter",
    "OUTPUTS_KEY",
    "frame_files",
    "frame_name",
    "prepare_run_dir",
    "scene_spacing",
    "read_frame",
    "read_frames",
    "remove_tmp_files",
    "run_outputs",
]

#: Sub-folder of a run folder holding the ``.npz`` frames.
FRAMES_DIR = "frames"
#: Sub-folder of a run folder holding the ``.vtu`` frames and the collection.
VTK_DIR = "vtk"
#: File name of the ParaView collection inside :data:`VTK_DIR`.
PVD_NAME = "run.pvd"

_FRAME_KEYS = ("time", "x", "v", "rho", "p")
_NPZ_RE = re.compile(r"^frame_(\d{6,})\.npz$")
_VTU_RE = re.compile(r"^frame_(\d{6,})\.vtu$")
_FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def frame_name(index: int) -> str:
    """File stem of frame ``index``: ``frame_000042`` (six digits, more past 999999)."""
    return f"frame_{index:06d}"


@dataclass(frozen=True, eq=False, repr=False)
class Frame:
    """One stored frame of particle data.

    ``eq=False``: frames compare by identity, since ``==`` on numpy arrays has no single truth
    value; compare fields with ``numpy.testing`` instead. Each read gives fresh, writable
    arrays that share nothing with the file or with other frames.

    Attributes:
        index: frame number, 0 for the first frame of the run.
        time: simulated time of the frame in seconds.
        x: positions, shape (N, 3).
        v: velocities, shape (N, 3).
        rho: densities, shape (N,).
        p: pressures, shape (N,).
    """

    index: int
    time: float
    x: np.ndarray
    v: np.ndarray
    rho: np.ndarray
    p: np.ndarray

    @property
    def n(self) -> int:
        """Number of particles."""
        return int(self.x.shape[0])

    def __repr__(self) -> str:
        """A one-line summary; the arrays themselves would fill the screen."""
        return f"Frame(index={self.index}, time={self.time!r}, n={self.n}, dtype={self.x.dtype})"


def _list_indexed(folder: Path, pattern: re.Pattern[str]) -> list[tuple[int, Path]]:
    """Files of ``folder`` whose names match ``pattern``, as sorted ``(index, path)`` pairs."""
    if not folder.is_dir():
        return []
    found = []
    for entry in os.scandir(folder):
        match = pattern.match(entry.name)
        if match and entry.is_file():
            found.append((int(match.group(1)), Path(entry.path)))
    found.sort()
    return found


def _frames_dir(run_dir: str | os.PathLike[str]) -> Path:
    """The frames folder of ``run_dir``; ``FileNotFoundError`` naming it when it is absent."""
    folder = Path(run_dir) / FRAMES_DIR
    if not folder.is_dir():
        raise FileNotFoundError(
            f"no frames folder {str(folder)!r}: {str(run_dir)!r} is not a run folder with "
            f"frames (FrameWriter creates {FRAMES_DIR}/ on opening)"
        )
    return folder


def read_frame(path: str | os.PathLike[str]) -> Frame:
    """Read one frame file (``frame_NNNNNN.npz``); the index comes from the file name."""
    path = Path(path)
    match = _NPZ_RE.match(path.name)
    if match is None:
        raise ValueError(f"{str(path)!r} is not a frame file (expected frame_NNNNNN.npz)")
    # allow_pickle=False: a frame holds plain arrays only, never objects to unpickle.
    with np.load(path, allow_pickle=False) as data:
        missing = [key for key in _FRAME_KEYS if key not in data.files]
        if missing:
            raise ValueError(f"frame file {str(path)!r} lacks the arrays {missing}")
        return Frame(
            index=int(match.group(1)),
            time=float(data["time"]),
            x=data["x"],
            v=data["v"],
            rho=data["rho"],
            p=data["p"],
        )


def frame_files(run_dir: str | os.PathLike[str]) -> list[tuple[int, Path]]:
    """The finished frame files of a run folder as sorted ``(index, path)`` pairs (temporary
    files of a killed writer left out). ``FileNotFoundError`` without a ``frames/`` folder."""
    return _list_indexed(_frames_dir(run_dir), _NPZ_RE)


def read_frames(run_dir: str | os.PathLike[str]) -> list[Frame]:
    """Read every finished frame of a run folder, sorted by index.

    Leftover temporary files of a killed writer (``.*.tmp``) are ignored. Raises
    ``FileNotFoundError`` when ``run_dir`` has no ``frames/`` folder; an existing but empty
    folder gives an empty list.
    """
    return [read_frame(path) for _, path in frame_files(run_dir)]


def _check_field(
    name: str, value: object, *, n: int | None, width: int | None, index: int
) -> np.ndarray:
    """Return ``value`` as a float32/float64 array of shape (n, width) or (n,), finite."""
    arr = np.asarray(value)
    if arr.dtype not in _FLOAT_DTYPES:
        raise TypeError(f"frame {index}: {name} must be float32 or float64, got {arr.dtype}")
    expected = "(N, 3)" if width else "(N,)"
    if arr.ndim != (2 if width else 1) or (width and arr.shape[1] != width):
        raise ValueError(f"frame {index}: {name} must have shape {expected}, got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(
            f"frame {index}: {name} has {arr.shape[0]} particles but x has {n} (shape {arr.shape})"
        )
    finite = np.isfinite(arr)
    if not finite.all():
        bad = np.flatnonzero(~finite.reshape(arr.shape[0], -1).all(axis=1))
        raise ValueError(
            f"refusing to write frame {index}: {name} has non-finite values (NaN or inf) at "
            f"{bad.size} particle(s), first at particle {int(bad[0])} "
            f"({name}[{int(bad[0])}] = {arr[bad[0]]}); nothing was written"
        )
    return arr


class FrameWriter:
    """Writes the frames of a run into ``run_dir`` (see the module docstring for the layout).

    Opening creates ``run_dir/frames/`` (and ``run_dir/vtk/`` when ``vtk``). Use it as a context
    manager or call :meth:`close` at the end.

    Reopening a run folder that already has frames (to resume a run) continues the numbering
    after the last finished frame, i.e. the highest-numbered ``frame_NNNNNN.npz``, and the
    collection ``run.pvd`` keeps the entries of the finished frames that have a ``.vtu`` (it is
    rebuilt from the ``.npz`` times, so a run killed before its last collection update is
    repaired at once). Leftovers of a killed writer are removed on opening: temporary
    ``.*.tmp`` files and ``.vtu`` files numbered past the last finished frame (a writer owns
    its run folder; two writers on one folder are not supported). Frames written later never
    overwrite finished ones.

    Args:
        run_dir: the run folder, created when missing.
        vtk: also write a ``.vtu`` per frame and keep ``vtk/run.pvd`` up to date.
    """

    def __init__(self, run_dir: str | os.PathLike[str], *, vtk: bool = True) -> None:
        self.run_dir = Path(run_dir)
        self.frames_dir = self.run_dir / FRAMES_DIR
        self.vtk_dir: Path | None = self.run_dir / VTK_DIR if vtk else None
        self._closed = False
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        remove_tmp_files(self.frames_dir)
        finished = _list_indexed(self.frames_dir, _NPZ_RE)
        self._next_index = finished[-1][0] + 1 if finished else 0
        self._pvd_entries: list[tuple[float, str]] = []
        if self.vtk_dir is not None:
            self.vtk_dir.mkdir(parents=True, exist_ok=True)
            remove_tmp_files(self.vtk_dir)
            self._resume_collection(finished)

    def _resume_collection(self, finished: list[tuple[int, Path]]) -> None:
        """Rebuild the collection entries of the finished frames and drop orphan ``.vtu``."""
        vtk_dir = self.vtk_dir
        if vtk_dir is None:
            return
        vtu_files = dict(_list_indexed(vtk_dir, _VTU_RE))
        for index, path in vtu_files.items():
            # A .vtu past the last .npz belongs to a frame a killed writer never finished; the
            # next write() would overwrite it anyway, removing it keeps vtk/ consistent now.
            if index >= self._next_index:
                path.unlink()
        for index, npz in finished:
            vtu = vtu_files.get(index)
            if vtu is None:
                continue  # written while VTK output was off: only the .npz exists
            with np.load(npz, allow_pickle=False) as data:
                time = float(data["time"])
            self._pvd_entries.append((time, vtu.name))
        if self._pvd_entries or self.pvd_path.exists():
            write_pvd(self.pvd_path, self._pvd_entries)

    @property
    def pvd_path(self) -> Path:
        """Path of the ParaView collection (``run_dir/vtk/run.pvd``); meaningless without VTK."""
        return self.run_dir / VTK_DIR / PVD_NAME

    @property
    def next_index(self) -> int:
        """Index the next :meth:`write` will get."""
        return self._next_index

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def write(
        self,
        time: float,
        x: np.ndarray,
        v: np.ndarray,
        rho: np.ndarray,
        p: np.ndarray,
    ) -> int:
        """Write one frame and return its index (0, 1, 2, ... in call order).

        ``x`` and ``v`` have shape (N, 3), ``rho`` and ``p`` shape (N,); each is float32 or
        float64 and is stored in its own dtype. Any NaN or infinity (in ``time`` too) raises a
        ``ValueError`` before anything is written, and the frame number is not used up; a
        wrong dtype raises ``TypeError``, a wrong shape ``ValueError``.
        """
        if self._closed:
            raise RuntimeError(f"FrameWriter for {str(self.run_dir)!r} is closed")
        index = self._next_index
        time_value = float(time)
        if not np.isfinite(time_value):
            raise ValueError(
                f"refusing to write frame {index}: time is {time_value}; nothing was written"
            )
        x = _check_field("x", x, n=None, width=3, index=index)
        n = x.shape[0]
        v = _check_field("v", v, n=n, width=3, index=index)
        rho = _check_field("rho", rho, n=n, width=None, index=index)
        p = _check_field("p", p, n=n, width=None, index=index)

        stem = frame_name(index)
        if self.vtk_dir is not None:
            # The .vtu goes first so that every finished frame (one with an .npz) has its .vtu.
            write_vtu(self.vtk_dir / f"{stem}.vtu", x=x, v=v, rho=rho, p=p)
        with atomic_path(self.frames_dir / f"{stem}.npz") as tmp, open(tmp, "wb") as f:
            # An open file, not a name: np.savez would append ".npz" to the temporary name.
            np.savez(f, time=np.float64(time_value), x=x, v=v, rho=rho, p=p)
        self._next_index = index + 1
        if self.vtk_dir is not None:
            self._pvd_entries.append((time_value, f"{stem}.vtu"))
            write_pvd(self.pvd_path, self._pvd_entries)
        return index

    def close(self) -> None:
        """Finish writing. Every file is already complete on disk; later writes raise."""
        self._closed = True

    def __enter__(self) -> FrameWriter:
        """Return the writer itself."""
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close the writer."""
        self.close()

    def __repr__(self) -> str:
        """Show the folder and the next index."""
        return (
            f"FrameWriter({str(self.run_dir)!r}, vtk={self.vtk_dir is not None}, "
            f"next_index={self._next_index})"
        )


def remove_tmp_files(folder: Path) -> None:
    """Remove temporary files a killed writer left in ``folder``."""
    for entry in os.scandir(folder):
        if is_tmp_name(entry.name) and entry.is_file():
            Path(entry.path).unlink(missing_ok=True)


#: The manifest's key listing what a run wrote into its folder (see :func:`prepare_run_dir`).
OUTPUTS_KEY = "outputs"
# What a run, a replay or an export writes: top-level files, and per folder the names of
# the files it writes there (a folder's other files are the user's).
_RUN_FILE_RE = re.compile(r"^(manifest\.json|scene(_\d+)?\.toml)$")
_FRAME_FILE_RE = re.compile(r"^frame_\d{6,}\.[a-z0-9]+$")
_RUN_FOLDERS: dict[str, tuple[str, ...]] = {
    FRAMES_DIR: (),
    VTK_DIR: (PVD_NAME,),
    "checkpoints": ("checkpoint.npz",),
    "surface": ("surface.json",),
}
_EXPORT_DIR = "export"
_EXPORT_FILES = (PVD_NAME, "export.json")


def run_outputs(
    *, vtk: bool, exports: tuple[str, ...] = (), checkpoints: bool = False
) -> list[str]:
    """The manifest's ``outputs`` of a run: the files and folders it writes (folders end
    with ``/``), relative to the run folder."""
    return [
        "manifest.json",
        "scene.toml",
        f"{FRAMES_DIR}/",
        *([f"{VTK_DIR}/"] if vtk else []),
        *(f"{_EXPORT_DIR}/{fmt}/" for fmt in exports),
        *(["checkpoints/"] if checkpoints else []),
    ]


def _listed_outputs(out: Path) -> list[str] | None:
    """The ``outputs`` the manifest in ``out`` lists, or None where it lists none (an older
    version's manifest, a replay's, an unreadable one)."""
    import json

    try:
        manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    listed = manifest.get(OUTPUTS_KEY) if isinstance(manifest, dict) else None
    if not isinstance(listed, list) or not all(isinstance(x, str) for x in listed):
        return None
    return listed


def _run_files(folder: Path, own: tuple[str, ...]) -> list[Path]:
    """The files a run (or an export) writes in one of its folders: frames, ``own`` names,
    temporary files of a killed writer."""
    if not folder.is_dir():
        return []
    return [
        Path(entry.path)
        for entry in os.scandir(folder)
        if entry.is_file(follow_symlinks=False)
        and (_FRAME_FILE_RE.match(entry.name) or entry.name in own or is_tmp_name(entry.name))
    ]


def _same_file(path: Path, inputs: list[Path]) -> bool:
    for other in inputs:
        try:
            if os.path.samefile(path, other):
                return True
        except OSError:
            continue
    return False


def prepare_run_dir(
    out: str | os.PathLike[str], overwrite: bool, *, inputs: tuple = ()
) -> list[tuple[Path, str]]:
    """Create the run folder ``out`` for a new run. One that already holds a run (frames or a
    manifest) is refused with a ``ValueError`` unless ``overwrite``; then that run's files,
    and only those (the folder may hold the user's own), are removed first:

    * the files its manifest lists under ``outputs`` (:func:`run_outputs`); a manifest
      without the list (an older version, a replay) counts as listing ``manifest.json``,
      ``scene.toml`` and ``scene_N.toml``;
    * in the run folders (``frames/``, ``vtk/``, ``checkpoints/``, ``export/FORMAT/``,
      ``surface/``) the files a run or an export writes there (``frame_NNNNNN.*``,
      ``run.pvd``, ``checkpoint.npz``, ``export.json``, ``surface.json``, temporary files);
      a folder left empty goes too.

    Never removed: any file among ``inputs`` (the scene being run, say), and any other file.
    Returns the scene files the earlier rule (every ``scene*.toml``) would have removed but
    that were kept, each with the reason, so the caller can say so. ``OSError`` from the
    file system passes through."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} exists and is not a folder")
    frames = sorted((out / FRAMES_DIR).glob("frame_*.npz")) if out.is_dir() else []
    manifest = out / "manifest.json"
    if (frames or manifest.exists()) and not overwrite:
        what = f"{len(frames)} frame(s)" if frames else "manifest.json"
        raise ValueError(
            f"--out {str(out)!r} already holds a run ({what}); choose another folder or pass "
            f"--overwrite to replace it"
        )
    kept: list[tuple[Path, str]] = []
    if overwrite and out.is_dir():
        inputs = [Path(p) for p in inputs]
        listed = _listed_outputs(out)
        top = {
            name
            for name in (listed if listed is not None else os.listdir(out))
            if _RUN_FILE_RE.match(name)
        }
        for path in sorted(out.glob("scene*.toml")):
            candidate = path.name in top
            if _same_file(path, inputs) and (candidate or listed is None):
                kept.append((path, "this run's input scene"))
            elif not candidate and listed is None:
                kept.append((path, "not a file a run writes"))
        doomed = [out / name for name in sorted(top) if (out / name).is_file()]
        folders = [out / name for name in _RUN_FOLDERS]
        exports = out / _EXPORT_DIR
        export_folders = (
            sorted(p for p in exports.iterdir() if p.is_dir()) if exports.is_dir() else []
        )
        for folder in folders:
            doomed += _run_files(folder, _RUN_FOLDERS[folder.name])
        for folder in export_folders:
            doomed += _run_files(folder, _EXPORT_FILES)
        for path in doomed:
            if not _same_file(path, inputs):
                path.unlink(missing_ok=True)
        for folder in [*export_folders, exports, *folders]:
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
    out.mkdir(parents=True, exist_ok=True)
    return kept


def scene_spacing(scene: dict, source: str) -> float:
    """The initial particle spacing of a run, m, from its parsed ``scene.toml`` (``source``
    names the file in messages): ``[derived] particle_spacing``, else ``smoothing_length``
    from ``[derived]`` or, where the scene set it, ``[params]``, over the solver's
    :attr:`~hybridfluid.solver.base.Solver.h_over_spacing` (2 for WCSPH and PBF, 3 for the
    accurate solver). ``ValueError`` when none is there or one is not a length > 0."""
    derived = scene.get("derived", {})
    params = scene.get("params", {})
    solver = params.get("solver", PARAM_SPECS["solver"].default)
    if solver not in SOLVERS:
        raise ValueError(f"{source}: [params] solver = {solver!r} is not a known solver")
    per_spacing = SOLVERS[solver].h_over_spacing
    candidates = [
        ("[derived] particle_spacing", derived.get("particle_spacing"), 1.0),
        ("[derived] smoothing_length", derived.get("smoothing_length"), per_spacing),
        ("[params] smoothing_length", params.get("smoothing_length"), per_spacing),
    ]
    for where, value, divisor in candidates:
        if value is None:
            continue
        if (
            isinstance(value, bool)
            or not isinstance(value, (int, float))
            or not (math.isfinite(value) and value > 0)
        ):
            raise ValueError(f"{source}: {where} = {value!r} is not a length > 0")
        return float(value) / divisor
    raise ValueError(f"{source} has no [derived] particle_spacing nor smoothing_length")
