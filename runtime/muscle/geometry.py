"""Muscle meshes with compartments: a parametric Tibialis-Anterior-like generator and user meshes.

A :class:`MuscleMesh` is a 27-node hexahedral :class:`~myoforge.runtime.mechanics.HexMesh` (the
mechanics solver's mesh, so the same object goes to :class:`~myoforge.runtime.mechanics.Mechanics`)
plus its compartments (thesis 4.2.2: elements, seed elements, the fibre's xi direction and the
seed face) and the node sets of the two faces a simulation fixes (proximal and distal).

The generated muscle (:func:`tibialis_anterior_mesh`) is a bipennate block: a superficial and a deep
compartment on either side of an internal aponeurosis, fused there (shared nodes), with xi_1 of
every element along its compartment's fibres.  The fibres run from the outer surface of their
compartment (the superficial fascia, the deep surface on the tibia and interosseous membrane)
distally onto the aponeurosis at the compartment's pennation angle, so xi_1 is skewed against the
long axis (xi_3) as in the thesis' Fig. 4.6.  Coordinates in mm: z along the muscle (distal z = 0
to proximal), y from deep to superficial, x across.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..fem import HexMesh, read_mesh, tensor_basis, with_corners

# local node index b = i + 3 j + 9 k of the 27-node element at xi = (i, j, k) / 2
_LOCAL = np.array([[i, j, k] for k in range(3) for j in range(3) for i in range(3)])


def face_local_nodes(axis: int, value: int) -> np.ndarray:
    """Local indices of the 9 nodes on the face xi_axis = value (0 or 1), ordered by the other two
    local indices (lower axis first), so two elements with the same orientation list a shared face
    in the same order."""
    a, b = [d for d in range(3) if d != axis]
    on = _LOCAL[:, axis] == 2 * value
    idx = np.nonzero(on)[0]
    order = np.lexsort((_LOCAL[idx, a], _LOCAL[idx, b]))
    return idx[order]


@dataclass
class Compartment:
    """One muscle compartment (thesis 4.2.2's inputs).

    ``fibre_xi``: the xi direction (1, 2 or 3) the fibres follow in every element of it;
    ``seed_face``: 0 or 1, the value of that xi on the seed elements' seed face; fibres grow from
    there to the far face of the compartment."""

    name: str
    elements: np.ndarray
    seed_elements: np.ndarray
    fibre_xi: int = 1
    seed_face: int = 0


@dataclass
class MuscleMesh:
    mesh: HexMesh
    compartments: list[Compartment]
    proximal_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    distal_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    source: str = "generated"
    parameters: dict = field(default_factory=dict)

    def compartment_of_element(self) -> np.ndarray:
        out = -np.ones(len(self.mesh.elements), dtype=np.int64)
        for c, comp in enumerate(self.compartments):
            out[comp.elements] = c
        return out

    def fibre_directions(self) -> np.ndarray:
        """(ne, 27, 3) unit fibre directions at the mechanics' Gauss points (the compartment's xi
        direction), for ``Mechanics(mesh, material, fibre=...)``."""
        from ..fem import gauss_points

        pts, _ = gauss_points()
        _, dN = tensor_basis(pts, 2)
        Xe = self.mesh.nodes[self.mesh.elements]
        d = np.zeros((len(Xe), len(pts), 3))
        comp = self.compartment_of_element()
        for c, cp in enumerate(self.compartments):
            e = comp == c
            d[e] = np.einsum("eaI,qa->eqI", Xe[e], dN[:, :, cp.fibre_xi - 1])
        unset = comp < 0
        d[unset] = np.einsum("eaI,qa->eqI", Xe[unset], dN[:, :, 0])
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def compartment_face_nodes(self, compartment, which: str = "seed") -> np.ndarray:
        """Nodes of a compartment's fibre-origin surface (``"seed"``: the seed faces of its seed
        elements) or of the faces its fibres end on (``"end"``: the far faces of the element
        columns), e.g. to fix the deep compartment's origin on the tibia.  ``compartment``: index
        or name."""
        if isinstance(compartment, str):
            names = [c.name for c in self.compartments]
            if compartment not in names:
                raise ValueError(f"no compartment {compartment!r}; the mesh has {names}")
            compartment = names.index(compartment)
        comp = self.compartments[compartment]
        if which not in ("seed", "end"):
            raise ValueError(f"which must be 'seed' or 'end', got {which!r}")
        el = self.mesh.elements
        ax = comp.fibre_xi - 1
        if which == "seed":
            faces = el[comp.seed_elements][:, face_local_nodes(ax, comp.seed_face)]
        else:
            starts = {frozenset(el[e, face_local_nodes(ax, comp.seed_face)].tolist()) for e in comp.elements}
            far = face_local_nodes(ax, 1 - comp.seed_face)
            ends = [e for e in comp.elements if frozenset(el[e, far].tolist()) not in starts]
            faces = el[ends][:, far]
        return np.unique(faces.ravel())

    def centroid(self, nodes) -> np.ndarray:
        return self.mesh.nodes[np.asarray(nodes)].mean(axis=0)

    def line_of_action(self) -> np.ndarray:
        """Unit vector from the distal face's centroid to the proximal face's."""
        if len(self.proximal_nodes) == 0 or len(self.distal_nodes) == 0:
            raise ValueError("the mesh has no proximal/distal face to define a line of action")
        v = self.centroid(self.proximal_nodes) - self.centroid(self.distal_nodes)
        return v / np.linalg.norm(v)

    def write_vtu(self, path):
        """The mesh with per-element compartment index, fibre xi direction and seed face (what
        :func:`muscle_from_file` reads back) and the fibre direction at the element centre."""
        m = self.mesh
        centre = np.array([[0.5, 0.5, 0.5]])
        _, dN = tensor_basis(centre, 2)
        comp = self.compartment_of_element()
        fx = np.zeros((len(m.elements), 3))
        Xe = m.nodes[m.elements]
        for c, cp in enumerate(self.compartments):
            e = comp == c
            fx[e] = np.einsum("eaI,a->eI", Xe[e], dN[0, :, cp.fibre_xi - 1])
        n = np.linalg.norm(fx, axis=1, keepdims=True)
        fx = np.divide(fx, n, out=np.zeros_like(fx), where=n > 0)
        fxi = np.zeros(len(m.elements), dtype=np.int64)
        sface = np.zeros(len(m.elements), dtype=np.int64)
        for c, cp in enumerate(self.compartments):
            fxi[comp == c], sface[comp == c] = cp.fibre_xi, cp.seed_face
        from ..vtk import write_hex27

        write_hex27(path, m.nodes, m.elements,
                    cell_data={"compartment": comp, "fibre_xi": fxi, "seed_face": sface, "fibre_direction": fx})


# -- the generated Tibialis-Anterior-like muscle -------------------------------------------------

@dataclass
class TAParameters:
    """Dimensions [mm] and angles [degrees] of the generated muscle.

    Defaults are adult human Tibialis Anterior values (docs/muscle.md gives the sources):
    fibre length 63-68 mm and pennation about 10 degrees, muscle length about 26 cm (Ward et al.
    2009, Clin Orthop Relat Res, cadaveric), a deep compartment thicker and more pennate than the
    superficial one (Martin-Rodriguez et al. 2023, J Anat: by 1.9 mm and 1.1 degrees in men), a
    belly about 30 mm wide and 24 mm thick that tapers toward both ends.  ``end_taper``: thickness and width at the ends as a fraction of the belly's.
    The aponeurosis is the surface y = aponeurosis_curvature * x^2."""

    aponeurosis_length: float = 230.0
    width: float = 30.0
    superficial_thickness: float = 11.0
    deep_thickness: float = 13.0
    superficial_pennation: float = 10.0
    deep_pennation: float = 11.0
    end_taper: float = 0.4
    aponeurosis_curvature: float = 0.01
    superficial_elements: tuple = (1, 1, 4)   # along xi_1 (fibres), xi_2 (width), xi_3 (length)
    deep_elements: tuple = (2, 1, 4)

    def check(self):
        for name in ("aponeurosis_length", "width", "superficial_thickness", "deep_thickness"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TA mesh: {name} must be > 0 mm, got {getattr(self, name)!r}")
        for name in ("superficial_pennation", "deep_pennation"):
            v = getattr(self, name)
            if not 0 < v < 90:
                raise ValueError(f"TA mesh: {name} must lie in (0, 90) degrees, got {v!r}")
        if not 0 < self.end_taper <= 1:
            raise ValueError(f"TA mesh: end_taper must lie in (0, 1], got {self.end_taper!r}")
        for name in ("superficial_elements", "deep_elements"):
            v = tuple(getattr(self, name))
            if len(v) != 3 or any(int(n) != n or n < 1 for n in v):
                raise ValueError(f"TA mesh: {name} must be three positive integers, got {v!r}")


def _taper(s, r):
    """1 at the belly (s = 1/2), r at the ends, smooth."""
    return r + (1.0 - r) * np.sin(np.pi * s)


def _structured(shape, mapping):
    """Nodes (from ``mapping(u, v, s)`` on the unit cube's node lattice) and 27-node elements of a
    structured block of ``shape`` elements."""
    n1, n2, n3 = shape
    u, v, s = np.meshgrid(np.linspace(0, 1, 2 * n1 + 1), np.linspace(0, 1, 2 * n2 + 1),
                          np.linspace(0, 1, 2 * n3 + 1), indexing="ij")
    X = mapping(u.ravel(order="F"), v.ravel(order="F"), s.ravel(order="F"))
    m1, m2 = 2 * n1 + 1, 2 * n2 + 1
    elems = []
    for e3 in range(n3):
        for e2 in range(n2):
            for e1 in range(n1):
                elems.append([(2 * e1 + i) + m1 * ((2 * e2 + j) + m2 * (2 * e3 + k))
                              for k in range(3) for j in range(3) for i in range(3)])
    return X, np.array(elems, dtype=np.int64)


def _merge(blocks, tol=1e-7):
    """Glue structured blocks by coincident nodes (within ``tol`` mm; a k-d tree, so no rounding
    grid can split a pair that coincides)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    nodes = np.concatenate([b[0] for b in blocks])
    offsets = np.cumsum([0] + [len(b[0]) for b in blocks])
    elems = [b[1] + o for b, o in zip(blocks, offsets)]
    pairs = cKDTree(nodes).query_pairs(tol, output_type="ndarray")
    n = len(nodes)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    _, label = connected_components(graph, directed=False)
    # number the merged nodes in order of first appearance
    _, first = np.unique(label, return_index=True)
    order = np.argsort(first)
    rank = np.empty(len(first), dtype=np.int64)
    rank[order] = np.arange(len(first))
    new_nodes = nodes[first[order]]
    return new_nodes, [rank[label[e]] for e in elems]


def tibialis_anterior_mesh(params: TAParameters | None = None, **overrides) -> MuscleMesh:
    """The generated TA-like muscle: superficial and deep compartments (4 and 8 elements by
    default) fused along the aponeurosis; xi_1 along the fibres, seed face xi_1 = 0 (the outer
    surface of each compartment), fibres end on the aponeurosis."""
    p = params or TAParameters()
    if overrides:
        p = TAParameters(**{**p.__dict__, **overrides})
    p.check()
    L, W, r, kap = p.aponeurosis_length, p.width, p.end_taper, p.aponeurosis_curvature

    def side(thickness, pennation, sign):
        tan = math.tan(math.radians(pennation))

        def mapping(u, v, s):
            w = W * _taper(s, r)
            # the deep compartment runs xi_2 the other way so both are right-handed
            x = (v - 0.5) * w if sign > 0 else (0.5 - v) * w
            y_ap = kap * x ** 2
            t = thickness * _taper(s, r)
            y = y_ap + sign * (1.0 - u) * t
            z = s * L + (1.0 - u) * t / tan
            return np.stack([x, y, z], -1)

        return mapping

    sup = _structured(p.superficial_elements, side(p.superficial_thickness, p.superficial_pennation, +1))
    deep = _structured(p.deep_elements, side(p.deep_thickness, p.deep_pennation, -1))
    nodes, (e_sup, e_deep) = _merge([sup, deep], tol=1e-7)
    elements = np.concatenate([e_sup, e_deep])
    ns, nd = len(e_sup), len(e_deep)
    labels = np.r_[np.zeros(ns, dtype=np.int64), np.ones(nd, dtype=np.int64)]
    mesh = with_corners(nodes, elements, labels)

    def seeds(first, shape):
        # elements of the first layer along xi_1 (local index e1 = 0)
        n1, n2, n3 = shape
        return np.array([first + e1 + n1 * (e2 + n2 * e3) for e3 in range(n3) for e2 in range(n2)
                         for e1 in range(1)], dtype=np.int64)

    comps = [Compartment("superficial", np.arange(ns), seeds(0, p.superficial_elements), 1, 0),
             Compartment("deep", np.arange(ns, ns + nd), seeds(ns, p.deep_elements), 1, 0)]
    # the ends: faces xi_3 = 0 (distal) and xi_3 = 1 (proximal) of the first and last element layers
    f0, f1 = face_local_nodes(2, 0), face_local_nodes(2, 1)
    n3s, n3d = p.superficial_elements[2], p.deep_elements[2]
    per_s = p.superficial_elements[0] * p.superficial_elements[1]
    per_d = p.deep_elements[0] * p.deep_elements[1]
    distal = np.unique(np.r_[elements[:per_s][:, f0].ravel(), elements[ns:ns + per_d][:, f0].ravel()])
    proximal = np.unique(np.r_[elements[ns - per_s:ns][:, f1].ravel(), elements[ns + nd - per_d:][:, f1].ravel()])
    assert n3s > 0 and n3d > 0
    return MuscleMesh(mesh, comps, proximal, distal, "tibialis_anterior", dict(p.__dict__))


def _cell_arrays(path, names):
    """Per-element cell data of the 27-node hexahedra in a mesh file, by name (None where absent);
    one read of the file."""
    import meshio

    mm = meshio.read(path)
    return {name: (np.concatenate([mm.cell_data[name][i] for i, c in enumerate(mm.cells) if c.type == "hexahedron27"])
                   if name in mm.cell_data else None) for name in names}


def muscle_from_file(path, compartments: list[Compartment] | None = None, labels: str | None = "compartment",
                     proximal=None, distal=None) -> MuscleMesh:
    """A user's muscle: any 27-node hexahedral mesh meshio reads.  Compartments either given, or
    one per distinct value of the cell-data ``labels``; each compartment's fibre xi direction and
    seed face from the cell data ``fibre_xi`` (1, 2, 3) and ``seed_face`` (0, 1) where the file
    has them (they must be uniform within a compartment), else xi_1 from xi_1 = 0; seed elements
    those whose seed face is on the compartment's boundary.  ``proximal`` / ``distal``: node index
    arrays, or callables on the node positions (m, 3) -> bool."""
    mesh = read_mesh(path, labels=labels if compartments is None else None)
    if compartments is None:
        if mesh.labels is None:
            raise ValueError(f"{path}: no compartments given and no {labels!r} cell data")
        per_el = _cell_arrays(path, ("fibre_xi", "seed_face"))
        compartments = []
        for value in np.unique(mesh.labels):
            els = np.nonzero(mesh.labels == value)[0]
            opts = {}
            for key, default, allowed in (("fibre_xi", 1, (1, 2, 3)), ("seed_face", 0, (0, 1))):
                arr = per_el[key]
                if arr is None:
                    opts[key] = default
                    continue
                vals = np.unique(np.asarray(arr)[els])
                if len(vals) != 1 or int(vals[0]) not in allowed:
                    raise ValueError(f"{path}: cell data {key!r} must be one of {allowed} and the same on every element "
                                     f"of compartment {labels}={value}; it has {sorted(vals.tolist())}")
                opts[key] = int(vals[0])
            compartments.append(Compartment(f"{labels}={value}", els, np.zeros(0, dtype=np.int64), **opts))
    out = MuscleMesh(mesh, compartments, source=str(path))
    for c in out.compartments:
        if c.seed_elements is None or len(c.seed_elements) == 0:
            c.seed_elements = boundary_seed_elements(out, c)
    for name, sel in (("proximal", proximal), ("distal", distal)):
        if sel is None:
            continue
        nodes = np.nonzero(np.asarray(sel(mesh.nodes), dtype=bool))[0] if callable(sel) else np.asarray(sel)
        setattr(out, f"{name}_nodes", nodes.astype(np.int64))
    return out


def _face_key(elements, e, axis, value):
    return frozenset(elements[e, face_local_nodes(axis, value)].tolist())


def boundary_seed_elements(mm: MuscleMesh, comp: Compartment) -> np.ndarray:
    """The compartment's elements whose seed face has no neighbour in the compartment."""
    elements = mm.mesh.elements
    ax = comp.fibre_xi - 1
    other = {_face_key(elements, e, ax, 1 - comp.seed_face): e for e in comp.elements}
    return np.array([e for e in comp.elements if _face_key(elements, e, ax, comp.seed_face) not in other],
                    dtype=np.int64)
