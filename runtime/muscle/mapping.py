"""From motor-unit representative fibres (MURFs) to the mechanics' Gauss points (thesis 5.1, steps 2-3).

**Grid points from their MURF.**  Every mechanical grid point of a unit's
fibres takes its MURF's value at the same arc-length distance from the
neuromuscular junction: the grid point's distance along its own fibre from
the fibre's centre (half its length), and the MURF node at that distance
from the MURF's stimulated centre node.  The MURF is stimulated at its
centre, so the wave runs both ways from the junction, as in the mechanical
fibre.  Values between MURF nodes are linearly interpolated.  A mechanical
fibre longer than the MURF has grid points beyond the MURF's ends: they take
the value at the MURF's end node (the farthest point the MURF resolves) and
:attr:`MurfMap.beyond` counts them, so a run can say so.

**Gauss points from grid points (the averaging region).**  Each Gauss point
of the 3 x 3 x 3 rule owns the sub-box of its element, in the element's xi
coordinates, bounded at the cumulative Gauss weights: xi in [0, 5/18),
[5/18, 13/18), [13/18, 1] along each direction.  These 27 sub-boxes tile the
element, and each holds the share of the element's reference volume that its
Gauss point integrates (exactly so for an affine element).  A Gauss point's
value is the mean of the grid points in its sub-box, each weighted by the
fibre length it stands for (half of each adjacent segment).  A sub-box with no
grid point takes its element's mean; an element with no grid point has no
fibres and gets 0 (no activation).  So a uniform field maps exactly wherever
there are fibres, a field confined to one unit's fibres stays in the elements
those fibres cross, and the result does not depend on the order of fibres
(a weighted mean).

Both maps are sparse matrices, assembled once; one millisecond of mapping is
one sparse matrix-vector product.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sps

from ..fem import gauss_points
from .fibres import Fibres

GAUSS_BOUNDARIES = np.array([5.0 / 18.0, 13.0 / 18.0])


def arc_lengths(fibres: Fibres):
    """Per grid point: its fibre's index, its arc length from the fibre's first point, and the fibre
    length it stands for (half of each adjacent segment)."""
    n = len(fibres.x)
    fibre = np.repeat(np.arange(len(fibres)), fibres.counts())
    seg = np.zeros(n)
    seg[1:] = np.linalg.norm(np.diff(fibres.x, axis=0), axis=1)
    seg[fibres.offsets[:-1]] = 0.0  # no segment across two fibres
    s = np.cumsum(seg)
    s -= np.repeat(s[fibres.offsets[:-1]], fibres.counts())
    nxt = np.zeros(n)
    nxt[:-1] = seg[1:]
    nxt[fibres.offsets[1:] - 1] = 0.0
    weight = 0.5 * (seg + nxt)
    single = fibres.counts() == 1
    weight[fibres.offsets[:-1][single]] = fibres.length[single]
    return fibre, s, weight


def junction_distance(fibres: Fibres) -> np.ndarray:
    """Per grid point: distance along its fibre from the fibre's centre (the neuromuscular junction)."""
    fibre, s, _ = arc_lengths(fibres)
    return np.abs(s - 0.5 * fibres.length[fibre])


@dataclass
class MurfMap:
    """Sparse (grid points, units x MURF nodes) interpolation: grid-point values = ``matrix @ murf.ravel()``
    for MURF values stacked unit by unit (``murf`` of shape (units, nodes))."""

    matrix: sps.csr_matrix
    n_units: int
    n_nodes: int
    beyond: int        # grid points farther from their junction than the MURF's half length
    max_distance: float

    @classmethod
    def build(cls, fibres: Fibres, fibre_unit: np.ndarray, n_units: int, murf_x: np.ndarray) -> "MurfMap":
        """``murf_x``: the MURF's node positions (mm, from 0 to its length), stimulated at the centre node."""
        murf_x = np.asarray(murf_x, dtype=float)
        n_nodes = len(murf_x)
        centre = (n_nodes - 1) // 2
        half = murf_x[centre:] - murf_x[centre]          # distances of the right half's nodes
        d = junction_distance(fibres)
        beyond = int(np.count_nonzero(d > half[-1] + 1e-9))
        dc = np.minimum(d, half[-1])
        k = np.clip(np.searchsorted(half, dc, side="right") - 1, 0, max(len(half) - 2, 0))
        if len(half) == 1:
            frac = np.zeros_like(dc)
        else:
            frac = (dc - half[k]) / (half[k + 1] - half[k])
        unit = np.asarray(fibre_unit)[np.repeat(np.arange(len(fibres)), fibres.counts())]
        col0 = unit * n_nodes + centre + k
        rows = np.arange(len(d))
        if len(half) == 1:
            m = sps.csr_matrix((np.ones(len(d)), (rows, col0)), shape=(len(d), n_units * n_nodes))
        else:
            m = sps.csr_matrix((np.concatenate([1.0 - frac, frac]),
                                (np.concatenate([rows, rows]), np.concatenate([col0, col0 + 1]))),
                               shape=(len(d), n_units * n_nodes))
        return cls(m, n_units, n_nodes, beyond, float(d.max()) if len(d) else 0.0)


def gauss_subcell(xi: np.ndarray) -> np.ndarray:
    """Index q = i + 3 j + 9 k of the Gauss sub-box holding each local point xi (m, 3) in [0, 1]^3."""
    b = np.stack([np.searchsorted(GAUSS_BOUNDARIES, xi[:, c], side="right") for c in range(3)], -1)
    return b[:, 0] + 3 * b[:, 1] + 9 * b[:, 2]


def gauss_average_matrix(fibres: Fibres, n_elements: int) -> sps.csr_matrix:
    """Sparse (elements x 27 Gauss points, grid points): the averaging described in the module docstring."""
    _, weight = gauss_points()
    nq = len(weight)
    _, _, w = arc_lengths(fibres)
    e = np.asarray(fibres.element, dtype=np.int64)
    q = gauss_subcell(np.asarray(fibres.xi, dtype=float))
    npts = len(e)
    pts = np.arange(npts)
    cell = sps.csr_matrix((w, (e * nq + q, pts)), shape=(n_elements * nq, npts))
    elem = sps.csr_matrix((w, (e, pts)), shape=(n_elements, npts))
    cell_sum = np.asarray(cell.sum(axis=1)).ravel()
    elem_sum = np.asarray(elem.sum(axis=1)).ravel()
    empty = cell_sum == 0
    # rows of empty sub-boxes: their element's weighted mean
    elem_rows = sps.csr_matrix(elem[np.repeat(np.arange(n_elements), nq)])
    keep = sps.diags(np.where(empty, 0.0, 1.0 / np.where(empty, 1.0, cell_sum)))
    fill_scale = np.where(empty & (np.repeat(elem_sum, nq) > 0), 1.0 / np.where(np.repeat(elem_sum, nq) > 0,
                                                                                 np.repeat(elem_sum, nq), 1.0), 0.0)
    return (keep @ cell + sps.diags(fill_scale) @ elem_rows).tocsr()


@dataclass
class ActivationMap:
    """MURF values (units x nodes) -> Gauss-point values (elements, 27): the two maps above, multiplied once."""

    murf: MurfMap
    average: sps.csr_matrix
    n_elements: int

    @classmethod
    def build(cls, fibres: Fibres, fibre_unit, n_units: int, murf_x, n_elements: int) -> "ActivationMap":
        return cls(MurfMap.build(fibres, fibre_unit, n_units, murf_x), gauss_average_matrix(fibres, n_elements),
                   n_elements)

    def grid_points(self, murf_values: np.ndarray) -> np.ndarray:
        """(units, nodes) -> one value per grid point."""
        return self.murf.matrix @ np.asarray(murf_values, dtype=float).ravel()

    def gauss_points(self, murf_values: np.ndarray) -> np.ndarray:
        """(units, nodes) -> (elements, 27)."""
        return (self.average @ self.grid_points(murf_values)).reshape(self.n_elements, -1)
