"""Finite-element pieces shared by the mechanics and the muscle structure.

Tensor-product Lagrange bases on [0, 1]^3 (triquadratic for the
displacement, trilinear for the pressure), 3 x 3 x 3 Gauss quadrature, the
27-node hexahedral mesh (:class:`HexMesh`) with its corner (pressure) nodes,
structured box meshes, and mesh I/O through meshio (VTK's node order).
Nothing here knows about materials or solvers: :mod:`.mechanics` solves on
these meshes, :mod:`.muscle` grows fibres through them and maps fibre data
onto their Gauss points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# -- 1D bases on [0, 1] --------------------------------------------------------

GAUSS3_X = np.array([0.5 - np.sqrt(0.15), 0.5, 0.5 + np.sqrt(0.15)])
GAUSS3_W = np.array([5.0, 8.0, 5.0]) / 18.0


def _q2(x):
    return np.stack([2 * (x - 0.5) * (x - 1), -4 * x * (x - 1), 2 * x * (x - 0.5)], -1)


def _dq2(x):
    return np.stack([4 * x - 3, -8 * x + 4, 4 * x - 1], -1)


def _q1(x):
    return np.stack([1 - x, x], -1)


def _dq1(x):
    return np.stack([-np.ones_like(x), np.ones_like(x)], -1)


def tensor_basis(points, order):
    """Values (nq, nb) and reference gradients (nq, nb, 3) of the 3D tensor-product basis at points (nq, 3).

    Basis index b = i + m j + m^2 k for the 1D indices (i, j, k) along xi_1, xi_2, xi_3, m = order + 1."""
    f, df = (_q2, _dq2) if order == 2 else (_q1, _dq1)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    fx, fy, fz = f(x), f(y), f(z)
    dx, dy, dz = df(x), df(y), df(z)
    N = np.einsum("qi,qj,qk->qkji", fx, fy, fz).reshape(len(points), -1)
    g1 = np.einsum("qi,qj,qk->qkji", dx, fy, fz).reshape(len(points), -1)
    g2 = np.einsum("qi,qj,qk->qkji", fx, dy, fz).reshape(len(points), -1)
    g3 = np.einsum("qi,qj,qk->qkji", fx, fy, dz).reshape(len(points), -1)
    return N, np.stack([g1, g2, g3], -1)


def gauss_points():
    """3 x 3 x 3 Gauss points on [0, 1]^3 and weights."""
    g = GAUSS3_X
    pts = np.array([[g[i], g[j], g[k]] for k in range(3) for j in range(3) for i in range(3)])
    w = np.array([GAUSS3_W[i] * GAUSS3_W[j] * GAUSS3_W[k] for k in range(3) for j in range(3) for i in range(3)])
    return pts, w


# -- meshes --------------------------------------------------------------------

@dataclass
class HexMesh:
    """27-node hexahedra (node b of an element at local xi = (i, j, k)/2, b = i + 3j + 9k) and their 8 corner nodes.

    ``nodes`` (n, 3) reference coordinates; ``elements`` (ne, 27) node indices; ``corners`` (ne, 8)
    indices into the pressure nodes ``pressure_nodes`` (which index ``nodes``)."""

    nodes: np.ndarray
    elements: np.ndarray
    corners: np.ndarray
    pressure_nodes: np.ndarray
    labels: np.ndarray | None = None

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_pressure(self) -> int:
        return len(self.pressure_nodes)


_CORNER_LOCAL = np.array([i + 3 * j + 9 * k for k in (0, 2) for j in (0, 2) for i in (0, 2)])


def with_corners(nodes, elements, labels=None):
    corner_nodes = np.unique(elements[:, _CORNER_LOCAL])
    index = -np.ones(len(nodes), dtype=np.int64)
    index[corner_nodes] = np.arange(len(corner_nodes))
    return HexMesh(nodes, elements, index[elements[:, _CORNER_LOCAL]], corner_nodes, labels)


# VTK's triquadratic hexahedron: 8 corners, 12 edge midpoints, 6 face centres (-x, +x, -y, +y, -z, +z),
# the centre; as our local indices i + 3 j + 9 k
VTK_HEX27 = np.array([0, 2, 8, 6, 18, 20, 26, 24, 1, 5, 7, 3, 19, 23, 25, 21, 9, 11, 17, 15,
                      12, 14, 10, 16, 4, 22, 13])


def read_mesh(path, labels: str | None = None) -> HexMesh:
    """A 27-node hexahedral mesh from any file meshio reads (VTK's node order); ``labels``: the cell-data
    name of per-element labels (e.g. compartments), if any."""
    import meshio

    from .io import regular_file

    regular_file(path, "mesh file")
    try:
        mm = meshio.read(path)
    except Exception as exc:  # meshio raises many types
        raise ValueError(f"{path}: cannot read the mesh ({exc})") from None
    blocks = [(i, c) for i, c in enumerate(mm.cells) if c.type == "hexahedron27"]
    if not blocks:
        kinds = ", ".join(sorted({c.type for c in mm.cells})) or "none"
        raise ValueError(f"{path}: no 27-node hexahedra (hexahedron27) in the mesh; cell types: {kinds}")
    elements = np.concatenate([c.data for _, c in blocks])
    ours = np.empty_like(elements)
    ours[:, VTK_HEX27] = elements
    lab = None
    if labels is not None:
        if labels not in mm.cell_data:
            raise ValueError(f"{path}: no cell data named {labels!r}; has {sorted(mm.cell_data)}")
        lab = np.concatenate([mm.cell_data[labels][i] for i, _ in blocks])
    return with_corners(np.asarray(mm.points[:, :3], dtype=float), ours.astype(np.int64), lab)


def box_mesh(size=(1.0, 1.0, 1.0), shape=(1, 1, 1), mapping=None) -> HexMesh:
    """A structured mesh of ``shape`` (nx, ny, nz) 27-node elements on the box [0, size].

    ``mapping(X) -> X'`` (arrays (n, 3)) maps the node positions, e.g. to skew or curve the block; the
    elements stay isoparametric (their geometry is the quadratic interpolation of the mapped nodes)."""
    nx, ny, nz = shape
    gx, gy, gz = (np.linspace(0.0, s, 2 * n + 1) for s, n in zip(size, shape))
    X, Y, Z = np.meshgrid(gx, gy, gz, indexing="ij")
    nodes = np.stack([X.ravel(order="F"), Y.ravel(order="F"), Z.ravel(order="F")], -1)
    mx, my = 2 * nx + 1, 2 * ny + 1

    def nid(i, j, k):
        return i + mx * (j + my * k)

    elements = []
    for ez in range(nz):
        for ey in range(ny):
            for ex in range(nx):
                elements.append([nid(2 * ex + i, 2 * ey + j, 2 * ez + k)
                                 for k in range(3) for j in range(3) for i in range(3)])
    elements = np.array(elements, dtype=np.int64)
    if mapping is not None:
        nodes = np.asarray(mapping(nodes), dtype=float)
    return with_corners(nodes, elements)


def element_geometry(mesh: HexMesh):
    """Per element and Gauss point: dX/dxi (ne, nq, 3, 3), its determinant (ne, nq), the weights (nq,)."""
    pts, w = gauss_points()
    _, dN2 = tensor_basis(pts, 2)
    Jac = np.einsum("eaI,qaj->eqIj", mesh.nodes[mesh.elements], dN2)
    return Jac, np.linalg.det(Jac), w


def element_volumes(mesh: HexMesh) -> np.ndarray:
    """Volume of each element (Gauss quadrature of det dX/dxi); NaN for an element that is inverted or
    degenerate at some Gauss point (det <= 0)."""
    _, det, w = element_geometry(mesh)
    vol = det @ w
    vol[np.any(det <= 0, axis=1)] = np.nan
    return vol
