"""Mechanical fibres grown through a muscle mesh (thesis 4.2.2).

Per compartment: seed points on the seed faces of the seed elements, spaced D_fibre / sin(theta)
in both in-face directions (eqs. 4.4-4.5; evenly in xi as the thesis, or, by default, per row
evenly across the fibres, see below); from each seed a fibre grows along
the compartment's fibre xi direction with grid points GP_spacing apart in Cartesian distance
(eqs. 4.6-4.9), crossing into the next element of the compartment with the other two xi kept,
until the compartment's far face.

Two places where the extracted text cannot be taken literally:

* eq. 4.7 prints ``dxi_new = dxi_old / ((GP - dX) / GP)``, which divides by zero at convergence
  and flips sign when dX > GP; the text around it ("modified ... until |GP - dX| <= ErrTol")
  describes a rescaling of the step to the wanted length, which is what we do:
  ``dxi_new = dxi_old * GP / dX``, safeguarded by bisection inside the bracket found so far;
* the number of seed points along a face direction is ``round(l sin(theta) / D)`` (the averaged
  edge length divided by the spacing of eq. 4.4), at least one, placed at xi = (k + 1/2) / n.

Seeds evenly spaced in xi (``seeding="xi"``, the thesis) crowd where an element's width varies
along the face (the thesis warns of it: "equal xi spacing does not necessarily give ... equal
spacing in Cartesian coordinates"); on the tapered TA-like mesh the fibres end up 0.86 D apart on
average, down to 0.66 D.  The default ``seeding="arc_length"`` keeps eq. 4.4's rule but applies
it per row: rows evenly spaced across the fibres (arc length times the sine of the local angle
to the fibre direction, eq. 4.4 in integral form), each row with its own count from its own
extent (averaged over the element column like eq. 4.5), its seeds evenly spaced the same way.
On a parallelogram face this is the thesis' lattice.

Positions are in mm; ``diameter`` and ``gp_spacing`` in mm too (the configuration file takes the
thesis' micrometres for the diameter).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import FibreGrowthError  # noqa: F401 - importable from here too
from ..fem import tensor_basis
from .geometry import Compartment, MuscleMesh, face_local_nodes

_CORNERS = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], dtype=float)


@dataclass
class Fibres:
    """All mechanical fibres.  Per fibre f: grid points ``x[offsets[f]:offsets[f+1]]`` (mm) with
    their element and local xi; ``length`` (mm, seed to the compartment's end face), ``centre``
    (the point half way along: the neuromuscular junction), ``end`` (the point on the end face),
    ``compartment`` (index), ``seed_element``."""

    x: np.ndarray
    xi: np.ndarray
    element: np.ndarray
    offsets: np.ndarray
    compartment: np.ndarray
    seed_element: np.ndarray
    length: np.ndarray
    centre: np.ndarray
    end: np.ndarray
    diameter: float
    gp_spacing: float
    tolerance: float
    seed_spacing: dict = field(default_factory=dict)   # seed element -> (n_alpha, n_beta, theta_a, theta_b, l_a, l_b)
    stats: dict = field(default_factory=dict)

    def __len__(self):
        return len(self.offsets) - 1

    def points(self, f: int) -> np.ndarray:
        return self.x[self.offsets[f]:self.offsets[f + 1]]

    def counts(self) -> np.ndarray:
        return np.diff(self.offsets)

    def segment_lengths(self) -> np.ndarray:
        """Distances between consecutive grid points of the same fibre (all fibres, concatenated)."""
        d = np.linalg.norm(np.diff(self.x, axis=0), axis=1)
        keep = np.ones(len(d), dtype=bool)
        keep[self.offsets[1:-1] - 1] = False       # across two fibres
        return d[keep]


class _Geometry:
    """Evaluation of x(xi) and dx/dxi on a set of elements (vectorised over points)."""

    def __init__(self, mm: MuscleMesh):
        self.Xe = mm.mesh.nodes[mm.mesh.elements]

    def x(self, elem, xi):
        N, _ = tensor_basis(np.asarray(xi, dtype=float).reshape(-1, 3), 2)
        return np.einsum("qa,qai->qi", N, self.Xe[elem])

    def jac(self, elem, xi):
        _, dN = tensor_basis(np.asarray(xi, dtype=float).reshape(-1, 3), 2)
        return np.einsum("qaj,qai->qij", dN, self.Xe[elem])      # dx_i/dxi_j


def _columns(mm: MuscleMesh, comp: Compartment):
    """For each seed element, the chain of compartment elements along the fibre direction from the
    seed face to the far face.  Checks that the seed face is a boundary face of the compartment and
    that neighbours share the xi orientation (fibres keep the other two xi across a boundary)."""
    elements = mm.mesh.elements
    ax = comp.fibre_xi - 1
    members = set(int(e) for e in comp.elements)
    inward, outward = comp.seed_face, 1 - comp.seed_face
    start_face = face_local_nodes(ax, inward)
    far_face = face_local_nodes(ax, outward)
    by_start = {}
    for e in comp.elements:
        by_start.setdefault(frozenset(elements[e, start_face].tolist()), []).append(int(e))
    by_far = {frozenset(elements[e, far_face].tolist()): int(e) for e in comp.elements}
    columns = {}
    for s in comp.seed_elements:
        s = int(s)
        if s not in members:
            raise FibreGrowthError(f"compartment {comp.name!r}: seed element {s} is not one of its elements")
        key = frozenset(elements[s, start_face].tolist())
        if key in by_far and by_far[key] != s:
            raise FibreGrowthError(
                f"compartment {comp.name!r}: the seed face (xi_{comp.fibre_xi} = {comp.seed_face}) of seed "
                f"element {s} is not a face of the compartment's boundary: element {by_far[key]} lies beyond it")
        chain = [s]
        while True:
            e = chain[-1]
            nxt = by_start.get(frozenset(elements[e, far_face].tolist()), [])
            nxt = [n for n in nxt if n != e]
            if not nxt:
                break
            n = nxt[0]
            if not np.array_equal(elements[e, far_face], elements[n, start_face]):
                raise FibreGrowthError(
                    f"compartment {comp.name!r}: elements {e} and {n} share a face but not their xi orientation; "
                    f"fibres grow along xi_{comp.fibre_xi} keeping the other two xi (thesis 4.2.2), so neighbours "
                    f"along the fibre must be oriented alike")
            if n in chain:
                raise FibreGrowthError(f"compartment {comp.name!r}: the elements along xi_{comp.fibre_xi} from "
                                       f"seed element {s} form a loop")
            chain.append(n)
        columns[s] = chain
    return columns


def _seed_layout(geo: _Geometry, comp: Compartment, chain, diameter):
    """Eqs. 4.4-4.5: mean angles of the fibre direction to the two in-face directions and mean edge
    lengths over the corner nodes of the xi_f = const faces along the chain; the seed counts."""
    ax = comp.fibre_xi - 1
    a, b = [d for d in range(3) if d != ax]
    thetas, lengths = [], []
    for e in chain:
        J = geo.jac(np.full(8, e), _CORNERS)           # at the element's 8 corners
        g = J.transpose(0, 2, 1)                        # g[:, j] = dx/dxi_j
        gf = g[:, ax] / np.linalg.norm(g[:, ax], axis=1, keepdims=True)
        th = []
        for d in (a, b):
            gd = g[:, d] / np.linalg.norm(g[:, d], axis=1, keepdims=True)
            th.append(np.arccos(np.clip(np.abs(np.sum(gf * gd, axis=1)), 0.0, 1.0)))
        thetas.append(np.stack(th, -1))
        # edge lengths in a and b on the two xi_f faces: quadratic edges as two chords
        ls = []
        for d in (a, b):
            vals = []
            for fval in (0.0, 1.0):
                for o in (0.0, 1.0):
                    pts = np.zeros((3, 3))
                    pts[:, ax] = fval
                    pts[:, d] = (0.0, 0.5, 1.0)
                    pts[:, 3 - ax - d] = o
                    x = geo.x(np.full(3, e), pts)
                    vals.append(np.linalg.norm(x[1] - x[0]) + np.linalg.norm(x[2] - x[1]))
            ls.append(np.mean(vals))
        lengths.append(ls)
    theta = np.concatenate(thetas).mean(axis=0)
    ell = np.mean(lengths, axis=0)
    spacing = diameter / np.sin(theta)                  # eq. 4.4
    n = np.maximum(1, np.rint(ell / spacing)).astype(int)
    return n, theta, ell


def _line(geo, e, ax, fval, d, other, oval, m=33):
    """Points (m, 3) of the element line xi_d in [0, 1] at xi_ax = fval, xi_other = oval, and its xi."""
    xi = np.zeros((m, 3))
    xi[:, ax], xi[:, d], xi[:, other] = fval, np.linspace(0.0, 1.0, m), oval
    return geo.x(np.full(m, e), xi), xi


def _perp_length(geo, chain, ax, d, other, ovals, m=33):
    """For each xi_other in ``ovals``: the mean over the chain's xi_f faces of the length of the
    line xi_d in [0, 1] times the sine of the fibre direction's angle to it (trapezoidal rule), i.e.
    the line's extent across the fibres."""
    ovals = np.atleast_1d(np.asarray(ovals, dtype=float))
    k = len(ovals)
    xi = np.zeros((k, m, 3))
    xi[:, :, d] = np.linspace(0.0, 1.0, m)
    xi[:, :, other] = ovals[:, None]
    total = np.zeros(k)
    for e in chain:
        for fval in (0.0, 1.0):
            xi[:, :, ax] = fval
            flat = xi.reshape(-1, 3)
            x = geo.x(np.full(len(flat), e), flat).reshape(k, m, 3)
            J = geo.jac(np.full(len(flat), e), flat).reshape(k, m, 3, 3)
            gf, gd = J[..., :, ax], J[..., :, d]
            cos = np.sum(gf * gd, -1) / (np.linalg.norm(gf, axis=-1) * np.linalg.norm(gd, axis=-1))
            sin = np.sqrt(np.clip(1.0 - cos ** 2, 0.0, 1.0))
            seg = np.linalg.norm(np.diff(x, axis=1), axis=-1)
            total += np.sum(seg * 0.5 * (sin[:, 1:] + sin[:, :-1]), axis=1)
    return total / (2 * len(chain))


def _even_in_arc(geo, e, ax, fval, d, other, oval, n):
    """xi_d of n points at the centres of n equal pieces of the line on the seed face, measured
    across the fibres (arc length times the sine of the local angle to the fibre direction)."""
    x, xi = _line(geo, e, ax, fval, d, other, oval, m=129)
    J = geo.jac(np.full(len(xi), e), xi).transpose(0, 2, 1)
    gf = J[:, ax] / np.linalg.norm(J[:, ax], axis=1, keepdims=True)
    gd = J[:, d] / np.linalg.norm(J[:, d], axis=1, keepdims=True)
    sin = np.sqrt(np.clip(1.0 - np.sum(gf * gd, axis=1) ** 2, 0.0, 1.0))
    seg = np.linalg.norm(np.diff(x, axis=0), axis=1) * 0.5 * (sin[1:] + sin[:-1])
    cum = np.r_[0.0, np.cumsum(seg)]
    return np.interp((np.arange(n) + 0.5) / n * cum[-1], cum, xi[:, d])


def _arc_length_seeds(geo, comp, chain, diameter):
    """Seeds in rows: rows evenly spaced in arc length across one in-face direction, each row with
    its own count round(extent across the fibres / D) evenly spaced in arc length along it, so a
    face whose width varies (a tapered element) keeps the spacing D.  Rows run along the direction
    whose extent varies more over the face."""
    ax = comp.fibre_xi - 1
    a, b = [d for d in range(3) if d != ax]
    fval = float(comp.seed_face)
    e0 = chain[0]
    ext = {d: _perp_length(geo, chain, ax, d, o, (0.0, 0.5, 1.0)) for d, o in ((a, b), (b, a))}
    var = {d: np.ptp(ext[d]) / max(ext[d].mean(), 1e-300) for d in (a, b)}
    along, across = (a, b) if var[a] >= var[b] else (b, a)       # rows run along `along`
    n_rows = max(1, int(np.rint(ext[across][1] / diameter)))
    rows = _even_in_arc(geo, e0, ax, fval, across, along, 0.5, n_rows)
    counts = np.maximum(1, np.rint(_perp_length(geo, chain, ax, along, across, rows) / diameter)).astype(int)
    pts = []
    for r, n in zip(rows, counts):
        for u in _even_in_arc(geo, e0, ax, fval, along, across, r, n):
            p = np.zeros(3)
            p[along], p[across] = u, r
            pts.append(p)
    return np.array(pts), (along, across, n_rows)


def grow_fibres(mm: MuscleMesh, diameter: float, gp_spacing: float, tolerance: float = 0.01,
                max_iterations: int = 60, seeding: str = "arc_length") -> Fibres:
    """Seed and grow the fibres of every compartment.  ``diameter`` and ``gp_spacing`` in mm;
    ``tolerance``: ErrTol as a fraction of GP_spacing (the thesis: 0.01).  ``seeding``:
    ``"arc_length"`` (default: rows with their own counts, evenly spaced across the fibres, so a
    face whose width varies keeps the spacing D) or ``"xi"`` (the thesis: a lattice evenly spaced
    in xi with the counts of eqs. 4.4-4.5).  On a parallelogram face both give the same seeds."""
    if seeding not in ("xi", "arc_length"):
        raise ValueError(f"seeding must be 'xi' or 'arc_length', got {seeding!r}")
    if not diameter > 0:
        raise ValueError(f"fibre diameter must be > 0, got {diameter!r}")
    if not gp_spacing > 0:
        raise ValueError(f"grid-point spacing must be > 0, got {gp_spacing!r}")
    if not 0 < tolerance < 0.5:
        raise ValueError(f"tolerance must lie in (0, 0.5) (a fraction of the grid-point spacing), got {tolerance!r}")
    geo = _Geometry(mm)
    err_tol = tolerance * gp_spacing
    out_x, out_xi, out_el, counts = [], [], [], []
    comp_of, seed_of, lengths, centres, ends = [], [], [], [], []
    layout = {}
    iterations = 0
    for ci, comp in enumerate(mm.compartments):
        if comp.fibre_xi not in (1, 2, 3) or comp.seed_face not in (0, 1):
            raise FibreGrowthError(f"compartment {comp.name!r}: fibre_xi must be 1, 2 or 3 and seed_face 0 or 1")
        ax = comp.fibre_xi - 1
        a, b = [d for d in range(3) if d != ax]
        for s, chain in _columns(mm, comp).items():
            n, theta, ell = _seed_layout(geo, comp, chain, diameter)
            layout[s] = (int(n[0]), int(n[1]), float(theta[0]), float(theta[1]), float(ell[0]), float(ell[1]))
            if seeding == "xi":
                ua = (np.arange(n[0]) + 0.5) / n[0]
                ub = (np.arange(n[1]) + 0.5) / n[1]
                A, B = np.meshgrid(ua, ub, indexing="ij")
                fixed = np.zeros((A.size, 3))
                fixed[:, a], fixed[:, b] = A.ravel(), B.ravel()
            else:
                fixed, _ = _arc_length_seeds(geo, comp, chain, diameter)
            res = _grow_chain(geo, np.array(chain), fixed, ax, comp.seed_face, gp_spacing, err_tol, max_iterations)
            iterations += res["iterations"]
            for f in range(len(fixed)):
                out_x.append(res["x"][f])
                out_xi.append(res["xi"][f])
                out_el.append(res["el"][f])
                counts.append(len(res["x"][f]))
                comp_of.append(ci)
                seed_of.append(s)
                lengths.append(res["length"][f])
                centres.append(res["centre"][f])
                ends.append(res["end"][f])
    offsets = np.r_[0, np.cumsum(counts)].astype(np.int64)
    cat = (lambda v, w: np.concatenate(v) if v else np.zeros((0,) + w))
    return Fibres(cat(out_x, (3,)), cat(out_xi, (3,)), cat(out_el, ()).astype(np.int64), offsets,
                  np.array(comp_of, dtype=np.int64), np.array(seed_of, dtype=np.int64),
                  np.array(lengths), np.array(centres).reshape(-1, 3), np.array(ends).reshape(-1, 3),
                  float(diameter), float(gp_spacing), float(tolerance), layout,
                  {"iterations": iterations, "seeding": seeding})


def _grow_chain(geo, chain, fixed, ax, seed_face, gp, err_tol, max_iterations):
    """Grow all fibres seeded on one seed element, vectorised over the fibres.

    The fibre coordinate t runs from 0 (seed face) to len(chain) (far face) through the chain; the
    element is chain[floor(t)] and xi_f = frac(t) (or 1 - frac(t) when seeding on xi_f = 1)."""
    nf, nc = len(fixed), len(chain)

    def point(idx, t):
        k = np.minimum(np.floor(t).astype(int), nc - 1)
        loc = t - k
        xi = fixed[idx].copy()
        xi[:, ax] = loc if seed_face == 0 else 1.0 - loc
        el = chain[k]
        return geo.x(el, xi), xi, el

    t = np.zeros(nf)
    idx_all = np.arange(nf)
    x0, xi0, el0 = point(idx_all, t)
    xs, xis, els = [[p] for p in x0], [[p] for p in xi0], [[e] for e in el0]
    # the first step's guess: GP / |dx/dxi_f| at the seed
    J = geo.jac(el0, xi0)
    dt = gp / np.linalg.norm(J[:, :, ax], axis=1)
    active = np.ones(nf, dtype=bool)
    t_end = float(nc)
    current = x0.copy()
    total_iter = 0
    while active.any():
        idx = np.nonzero(active)[0]
        # does a full grid spacing still fit before the end face?
        xe, _, _ = point(idx, np.full(len(idx), t_end))
        room = np.linalg.norm(xe - current[idx], axis=1)
        done = room < gp - err_tol
        active[idx[done]] = False
        idx = idx[~done]
        if not len(idx):
            break
        lo = t[idx].copy()
        hi = np.full(len(idx), t_end)
        step = np.minimum(dt[idx], t_end - t[idx])
        cand = t[idx] + step
        ok = np.zeros(len(idx), dtype=bool)
        for _ in range(max_iterations):
            total_iter += 1
            x, _, _ = point(idx, cand)
            dX = np.linalg.norm(x - current[idx], axis=1)       # eq. 4.6
            ok = np.abs(gp - dX) <= err_tol                    # eq. 4.8
            if ok.all():
                break
            short = dX < gp
            lo = np.where(~ok & short, np.maximum(lo, cand), lo)
            hi = np.where(~ok & ~short, np.minimum(hi, cand), hi)
            scaled = t[idx] + (cand - t[idx]) * gp / np.maximum(dX, 1e-300)    # eq. 4.7, as meant
            inside = (scaled > lo) & (scaled < hi)
            new = np.where(inside, scaled, 0.5 * (lo + hi))
            cand = np.where(ok, cand, new)
        if not ok.all():
            bad = idx[~ok][0]
            raise FibreGrowthError(f"fibre growth did not meet the tolerance {err_tol:g} mm after "
                                   f"{max_iterations} iterations (fibre {bad} of seed element {chain[0]})")
        x, xi, el = point(idx, cand)
        dt[idx] = cand - t[idx]          # the next step's first guess (thesis: the updated dxi)
        t[idx] = cand
        current[idx] = x
        for j, f in enumerate(idx):
            xs[f].append(x[j])
            xis[f].append(xi[j])
            els[f].append(el[j])
    # end points, lengths (including the last partial segment to the end face), centres
    xe, _, _ = point(idx_all, np.full(nf, t_end))
    res = {"x": [], "xi": [], "el": [], "length": [], "centre": [], "end": [], "iterations": total_iter}
    for f in range(nf):
        pts = np.array(xs[f])
        poly = np.vstack([pts, xe[f]])
        seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
        cum = np.r_[0.0, np.cumsum(seg)]
        half = cum[-1] / 2
        j = min(int(np.searchsorted(cum, half, side="right")) - 1, len(seg) - 1)
        w = (half - cum[j]) / seg[j] if seg[j] > 0 else 0.0
        res["x"].append(pts)
        res["xi"].append(np.array(xis[f]))
        res["el"].append(np.array(els[f]))
        res["length"].append(cum[-1])
        res["centre"].append(poly[j] + w * (poly[j + 1] - poly[j]))
        res["end"].append(xe[f])
    return res
