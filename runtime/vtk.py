"""ParaView output: VTU files (through meshio, the field's mesh I/O library) and PVD time series.

Every VTU the runtime writes goes through these functions: the 27-node hexahedral muscle mesh (the mesh,
the mechanics' solution, each step of a series), point clouds (the grid points, the force vector), and
polylines (the fibres), so the cell type, the node ordering and the data layout are decided once.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .fem import VTK_HEX27


def _write(path, points, cells, point_data=None, cell_data=None) -> Path:
    import meshio

    meshio.Mesh(points, cells, point_data=point_data or {}, cell_data=cell_data or {}).write(path)
    return Path(path)


def write_hex27(path, nodes, elements, point_data=None, cell_data=None) -> Path:
    """A mesh of 27-node hexahedra (``elements`` in the project's lexicographic local order, written in VTK's
    ``hexahedron27`` order); ``cell_data`` values are one array per element (not yet wrapped in a list)."""
    cells = [("hexahedron27", np.asarray(elements)[:, VTK_HEX27])]
    return _write(path, nodes, cells, point_data, {k: [v] for k, v in (cell_data or {}).items()})


def write_points(path, points, point_data=None) -> Path:
    """A point cloud (one ``vertex`` cell per point), e.g. the grid points or a force vector's origin."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    return _write(path, points, [("vertex", np.arange(len(points)).reshape(-1, 1))], point_data)


def write_lines(path, points, segments, point_data=None, cell_data=None) -> Path:
    """Line segments ``segments[i] = (a, b)`` between points (the fibres); ``cell_data`` per segment."""
    return _write(path, points, [("line", segments)], point_data, {k: [v] for k, v in (cell_data or {}).items()})


def write_pvd(path, datasets) -> Path:
    """A ParaView collection of ``(timestep, part, file name)`` entries, written atomically."""
    from .io import atomic_write

    lines = ['<?xml version="1.0"?>', '<VTKFile type="Collection" version="0.1">', "  <Collection>"]
    for timestep, part, name in datasets:
        lines.append(f'    <DataSet timestep="{timestep}" part="{part}" file="{name}"/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    path = Path(path)
    atomic_write(path, lambda f: f.write("\n".join(lines)), text=True)
    return path
