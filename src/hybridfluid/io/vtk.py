"""VTK export of particle frames for ParaView: one ``.vtu`` per frame, one ``.pvd`` collection.

meshio is imported only when a ``.vtu`` file is written, so that importing the package (or
running without VTK output) does not pay for it.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from hybridfluid.io.atomic import atomic_path, write_atomic

__all__ = ["write_points_vtu", "write_pvd", "write_vtu"]


def write_vtu(
    path: str | os.PathLike[str],
    *,
    x: np.ndarray,
    v: np.ndarray,
    rho: np.ndarray,
    p: np.ndarray,
) -> None:
    """Write one particle frame as a VTK unstructured grid, atomically: the point data
    ``velocity`` (N, 3), ``density`` (N,) and ``pressure`` (N,) in the dtypes given (see
    :func:`write_points_vtu`). The arrays are not checked here;
    :class:`hybridfluid.io.FrameWriter` validates them first."""
    write_points_vtu(path, x, {"velocity": v, "density": rho, "pressure": p})


def write_points_vtu(
    path: str | os.PathLike[str], x: np.ndarray, point_data: dict[str, np.ndarray]
) -> None:
    """Write particles at ``x`` (N, 3) with ``point_data`` (name -> (N,) or (N, 3) array) as
    a VTK unstructured grid, atomically. Every particle is a ``VTK_VERTEX`` cell. The file is
    binary (zlib-compressed, base64-encoded inline data, as meshio writes it)."""
    # Lazy: meshio is a heavy import and only needed by runs that export VTK.
    import meshio

    n = x.shape[0]
    # One vertex cell per particle: ParaView shows point clouds without cells poorly (the
    # "Points" representation needs cells to render, filters such as Glyph need points only).
    vertices = np.arange(n, dtype=np.int64).reshape(n, 1)
    mesh = meshio.Mesh(points=x, cells=[("vertex", vertices)], point_data=dict(point_data))
    with atomic_path(path) as tmp:
        # The temporary name ends in .tmp, so the format cannot be guessed from it.
        meshio.write(tmp, mesh, file_format="vtu", binary=True, compression="zlib")


def write_pvd(path: str | os.PathLike[str], entries: Iterable[tuple[float, str]]) -> None:
    """Write a ParaView collection (``.pvd``) listing ``(time, file)`` pairs, atomically.

    ``file`` is written as given; pass names relative to the folder of ``path`` so that the
    run folder can be moved. Times are written with :func:`repr`, which round-trips floats.
    """
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    collection = ET.SubElement(root, "Collection")
    for time, file in entries:
        ET.SubElement(
            collection,
            "DataSet",
            timestep=repr(float(time)),
            group="",
            part="0",
            file=str(file),
        )
    ET.indent(root)
    data = ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"
    write_atomic(Path(path), data)
