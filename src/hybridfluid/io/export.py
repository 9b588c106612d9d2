"""Exports of a run's frames for the tools people render and analyse in.

``hybridfluid export RUN_DIR --format FMT`` (and ``hybridfluid run --export FMT``, frame by
frame as the run goes) writes one file per frame into ``RUN_DIR/export/FMT/``:

========  ==================  =============================================================
format    file                for
========  ==================  =============================================================
``vtk``   ``frame_N.vtu``     ParaView (and ``run.pvd``, the collection with the times),
                              written by meshio
``ply``   ``frame_N.ply``     Blender, Houdini: binary little-endian PLY by plyfile, one
                              ``vertex`` element with ``x, y, z`` and the fields as float
                              properties (``vx, vy, vz``, ``speed``, ``density``,
                              ``pressure``)
``csv``   ``frame_N.csv``     spreadsheets, pandas: a header row, one particle per row
``npz``   ``frame_N.npz``     NumPy: ``time``, ``x`` and the fields, each its own array
========  ==================  =============================================================

Positions are always written; ``fields`` chooses among :data:`FIELDS`. Every file goes
through :mod:`hybridfluid.io.atomic`, so an interrupted export leaves whole files only, and a
rerun skips the frames whose export is newer than the frame itself and was written with the
same fields (``export.json`` in the format's folder records them; other fields re-export
every frame).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridfluid.io.atomic import atomic_path, write_json
from hybridfluid.io.frames import Frame, frame_files, frame_name, read_frame, remove_tmp_files
from hybridfluid.io.vtk import write_points_vtu, write_pvd

__all__ = [
    "EXPORT_DIR",
    "FIELDS",
    "FORMATS",
    "ExportResult",
    "Exporter",
    "export_run",
    "export_surfaces",
    "parse_fields",
    "parse_formats",
]

#: Sub-folder of a run folder holding the exports, one folder per format.
EXPORT_DIR = "export"
#: The export formats, by name.
FORMATS = ("vtk", "ply", "csv", "npz")
#: The per-particle fields an export can carry besides the positions.
FIELDS = ("velocity", "speed", "density", "pressure")
_SUFFIX = {"vtk": ".vtu", "ply": ".ply", "csv": ".csv", "npz": ".npz"}
_OPTIONS_NAME = "export.json"
_PVD_NAME = "run.pvd"


def parse_formats(text: str | Sequence[str]) -> tuple[str, ...]:
    """'ply,vtk' (or a list of names) -> ('ply', 'vtk'); an unknown name is a ValueError that
    lists the formats."""
    names = text.split(",") if isinstance(text, str) else list(text)
    out: list[str] = []
    for name in (n.strip().lower() for n in names):
        if name not in FORMATS:
            raise ValueError(f"unknown export format {name!r}: choose from {', '.join(FORMATS)}")
        if name not in out:
            out.append(name)
    if not out:
        raise ValueError(f"no export format given: choose from {', '.join(FORMATS)}")
    return tuple(out)


def parse_fields(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """'speed,density' (or a list) -> the fields in :data:`FIELDS` order; None or 'all': every
    field; an unknown name is a ValueError that lists the fields."""
    if text is None or text == "all":
        return FIELDS
    names = text.split(",") if isinstance(text, str) else list(text)
    wanted = {n.strip().lower() for n in names if n.strip()}
    unknown = sorted(wanted - set(FIELDS))
    if unknown:
        raise ValueError(
            f"unknown field(s) {', '.join(unknown)}: choose from {', '.join(FIELDS)} "
            f"(positions are always written)"
        )
    return tuple(f for f in FIELDS if f in wanted)


def _columns(frame: Frame, fields: Iterable[str]) -> dict[str, np.ndarray]:
    """Named per-particle columns of ``frame``: x, y, z, then the fields' columns."""
    x = frame.x
    cols = {"x": x[:, 0], "y": x[:, 1], "z": x[:, 2]}
    for field in fields:
        if field == "velocity":
            cols.update(vx=frame.v[:, 0], vy=frame.v[:, 1], vz=frame.v[:, 2])
        elif field == "speed":
            v = frame.v.astype(np.float64)
            cols["speed"] = np.sqrt((v * v).sum(axis=1)).astype(frame.v.dtype)
        elif field == "density":
            cols["density"] = frame.rho
        elif field == "pressure":
            cols["pressure"] = frame.p
    return cols


def _write_ply(path: Path, frame: Frame, fields: Sequence[str]) -> None:
    import plyfile  # lazy: only PLY exports need it

    cols = _columns(frame, fields)
    vertex = np.empty(frame.n, dtype=[(name, a.dtype.str) for name, a in cols.items()])
    for name, a in cols.items():
        vertex[name] = a
    element = plyfile.PlyElement.describe(vertex, "vertex")
    data = plyfile.PlyData(
        [element], text=False, byte_order="<", comments=[f"hybridfluid time {frame.time!r}"]
    )
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        data.write(f)


def _write_csv(path: Path, frame: Frame, fields: Sequence[str]) -> None:
    cols = _columns(frame, fields)
    table = np.column_stack([a.astype(np.float64) for a in cols.values()])
    # %.9g round-trips float32; float64 frames get 17 digits
    fmt = "%.17g" if frame.x.dtype == np.float64 else "%.9g"
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(f"# time = {frame.time!r} s\n")
        np.savetxt(f, table, fmt=fmt, delimiter=",", header=",".join(cols), comments="")


def _write_npz(path: Path, frame: Frame, fields: Sequence[str]) -> None:
    arrays = {"time": np.float64(frame.time), "x": frame.x}
    cols = _columns(frame, fields)
    if "velocity" in fields:
        arrays["velocity"] = frame.v
    for name in ("speed", "density", "pressure"):
        if name in cols:
            arrays[name] = cols[name]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def _write_vtu(path: Path, frame: Frame, fields: Sequence[str]) -> None:
    data: dict[str, np.ndarray] = {}
    cols = _columns(frame, fields)
    if "velocity" in fields:
        data["velocity"] = frame.v
    for name in ("speed", "density", "pressure"):
        if name in cols:
            data[name] = cols[name]
    write_points_vtu(path, frame.x, data)


_WRITERS: dict[str, Callable[[Path, Frame, Sequence[str]], None]] = {
    "vtk": _write_vtu,
    "ply": _write_ply,
    "csv": _write_csv,
    "npz": _write_npz,
}


class Exporter:
    """Writes frames of one run in one format into ``RUN_DIR/export/FMT/``.

    Opening removes a killed writer's temporary files and, if ``export.json`` there records
    other fields, the frames exported with them. :meth:`write` exports one frame (unless it
    is already done); :meth:`close` writes ParaView's collection for ``vtk``.
    """

    def __init__(
        self, run_dir: str | os.PathLike[str], fmt: str, fields: Sequence[str] = FIELDS
    ) -> None:
        (self.fmt,) = parse_formats(fmt)
        self.fields = parse_fields(list(fields))
        self.run_dir = Path(run_dir)
        self.out_dir = self.run_dir / EXPORT_DIR / self.fmt
        self.suffix = _SUFFIX[self.fmt]
        self.out_dir.mkdir(parents=True, exist_ok=True)
        remove_tmp_files(self.out_dir)
        options = {"format": self.fmt, "fields": list(self.fields)}
        options_path = self.out_dir / _OPTIONS_NAME
        if _read_options(options_path) != options:
            for path in self.out_dir.glob(f"frame_*{self.suffix}"):
                path.unlink()
            (self.out_dir / _PVD_NAME).unlink(missing_ok=True)
            write_json(options_path, options)
        self._times: dict[str, float] = {}

    def path_of(self, index: int) -> Path:
        """The export file of frame ``index``."""
        return self.out_dir / f"{frame_name(index)}{self.suffix}"

    def is_done(self, index: int, source: Path) -> bool:
        """Whether frame ``index`` (read from ``source``) is exported already: its file exists
        and is no older than the frame."""
        path = self.path_of(index)
        try:
            return path.is_file() and path.stat().st_mtime_ns >= source.stat().st_mtime_ns
        except FileNotFoundError:
            return False

    def write(self, frame: Frame) -> Path:
        """Export ``frame``; returns the file written."""
        path = self.path_of(frame.index)
        _WRITERS[self.fmt](path, frame, self.fields)
        self._times[path.name] = frame.time
        return path

    def close(self) -> None:
        """Write ``run.pvd`` (vtk): every exported ``.vtu`` of the folder whose frame exists,
        with the frame's time (also those exported by an earlier, interrupted export)."""
        if self.fmt != "vtk":
            return
        frames = dict(frame_files(self.run_dir))
        entries = []
        for index, path in frames.items():
            name = self.path_of(index).name
            if name not in self._times:
                if not (self.out_dir / name).is_file():
                    continue
                with np.load(path, allow_pickle=False) as data:
                    self._times[name] = float(data["time"])
            entries.append((self._times[name], name))
        write_pvd(self.out_dir / _PVD_NAME, sorted(entries))


def _read_options(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):  # unreadable: exported again
        return None


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_run` did for one format."""

    fmt: str
    out_dir: Path
    written: int
    skipped: int


def export_run(
    run_dir: str | os.PathLike[str],
    fmt: str,
    *,
    fields: Sequence[str] | str | None = None,
    on_frame: Callable[[int, int], None] | None = None,
) -> ExportResult:
    """Export every finished frame of ``run_dir`` in format ``fmt`` (see the module
    docstring), skipping frames already exported with the same fields. ``on_frame(done,
    total)`` is called after each frame (a progress bar). Raises ``FileNotFoundError`` when
    ``run_dir`` has no frames folder and ``ValueError`` for an unknown format or field."""
    frames = frame_files(run_dir)
    exporter = Exporter(run_dir, fmt, parse_fields(fields))
    written = skipped = 0
    for done, (index, path) in enumerate(frames, start=1):
        if exporter.is_done(index, path):
            skipped += 1
        else:
            exporter.write(read_frame(path))
            written += 1
        if on_frame is not None:
            on_frame(done, len(frames))
    exporter.close()
    return ExportResult(exporter.fmt, exporter.out_dir, written, skipped)


def export_surfaces(
    run_dir: str | os.PathLike[str],
    options: object,
    *,
    suffix: str = ".ply",
    on_frame: Callable[[int, int], None] | None = None,
) -> ExportResult:
    """Reconstruct the fluid surface of every finished frame of ``run_dir`` with splashsurf
    (:mod:`hybridfluid.io.surface`; ``options`` a ``SurfaceOptions``) into
    ``RUN_DIR/surface/frame_NNNNNN.ply|obj``, skipping frames whose mesh is newer than the
    frame and was made with the same options and suffix (``surface.json`` records them;
    others redo every frame)."""
    import dataclasses

    from hybridfluid.io.surface import SURFACE_DIR, surface_frame, surface_path

    frames = frame_files(run_dir)
    out_dir = Path(run_dir) / SURFACE_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_tmp_files(out_dir)
    record = {"suffix": suffix, **dataclasses.asdict(options)}
    record.pop("multi_threading", None)  # how, not what
    record_path = out_dir / "surface.json"
    if _read_options(record_path) != record:
        for path in out_dir.glob("frame_*"):
            path.unlink()
        write_json(record_path, record)
    written = skipped = 0
    for done, (index, path) in enumerate(frames, start=1):
        mesh = surface_path(run_dir, index, suffix=suffix)
        if mesh.is_file() and mesh.stat().st_mtime_ns >= path.stat().st_mtime_ns:
            skipped += 1
        else:
            surface_frame(path, mesh, options)
            written += 1
        if on_frame is not None:
            on_frame(done, len(frames))
    return ExportResult("surface", out_dir, written, skipped)
