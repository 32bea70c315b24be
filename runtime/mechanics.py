"""Quasi-static incompressible finite elasticity: triquadratic displacement, trilinear pressure (Q2/Q1).

Total Lagrangian form (thesis 3.1.3, 3.2.4).  Unknowns: nodal displacements
u (27-node hexahedra) and a hydrostatic pressure p (8-node hexahedra on the
corner nodes).  With P = F S the first Piola-Kirchhoff stress, the residuals
are

    R_u[a, i] = int P_iJ dN_a/dX_J dV - (external forces)
    R_p[b]    = -int Np_b (J - 1) dV

and the consistent tangent is assembled from dP/dF and dP/dp (the system is
solved with SciPy's SuperLU, COLAMD ordering).  3 x 3 x 3 Gauss points per
element.

Material (eqs. 3.43-3.52): incompressible Mooney-Rivlin plus a Cauchy stress
along the local fibre direction a0 (unit, in the reference configuration),

    S = 2 c1 I + 2 c2 (I1 I - C) - p J C^-1 + J sigma_f(lambda)/lambda^2 a0 (x) a0,
    sigma_f = (A1 + A2)/140 sigma_passive f_passive(lambda) + A2/A2max sigma_active f_active(lambda),

lambda = |F a0| the fibre stretch (the fibre term is J F^-1 (sigma_f a a) F^-T
with a = F a0/lambda, eqs. 3.46-3.47).  Units: mm, N, MPa (N/mm^2); A_1, A_2
in micromolar.

The law's S and CC = 2 dS/dC at all Gauss points come from a C kernel that
codegen/material.py derives from the symbolic law with sympy (the tangent is
sympy's derivative) and prints with our generator; the package build
compiles it (``myoforge.runtime._material``).  A hand-written NumPy version
of the same law is the fallback and the tests' cross-check.  The element
contractions and assembly are vectorised NumPy (BLAS through einsum).
"""
from __future__ import annotations

import time as _time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sps
from scipy.sparse.linalg import splu

from .errors import IntegrationError, SeriesError  # noqa: F401 - SeriesError re-exported
from .fem import (GAUSS3_W, GAUSS3_X, VTK_HEX27, HexMesh, box_mesh, gauss_points, read_mesh,  # noqa: F401 - re-exported
                   tensor_basis, with_corners)
from .progress import Progress

# -- the material law ----------------------------------------------------------

# the loosest Newton tolerance :meth:`Mechanics.solve` takes, relative to the problem's scale: on a 3-unit whole
# muscle of 30 ms, 1e-6 moves the force trace by 5e-9 of its peak, 1e-4 by 4e-3 and 1e-2 by 0.2
MAX_TOL = 1e-6


@dataclass
class MuscleMaterial:
    """Mooney-Rivlin plus the thesis' fibre stress (eqs. 3.46-3.52); stresses in MPa."""

    c1: float       # MPa; the thesis gives no values for c1, c2 or A2_max, so they have no defaults
    c2: float       # MPa
    A2_max: float   # micromolar: "the maximum possible value of A_2" (eq. 3.51)
    sigma_passive: float = 0.3  # MPa (thesis 3.1.3)
    sigma_active: float = 0.3   # MPa
    lambda_ofl: float = 1.4
    crossbridges_total: float = 140.0  # micromolar (A_1 + A_2 normalisation, eq. 3.50)


def f_passive(lam, lambda_ofl=1.4):
    """Eq. 3.48 and its derivative: 0 (lambda <= 1), 0.05 (e^{6.6(lambda-1)} - 1), then linear beyond lambda_ofl."""
    lam = np.asarray(lam, dtype=float)
    e = 0.05 * (np.exp(6.6 * (np.minimum(lam, lambda_ofl) - 1.0)) - 1.0)
    f = np.where(lam <= 1.0, 0.0, np.where(lam <= lambda_ofl, e, 4.6244 * lam - 5.8234))
    df = np.where(lam <= 1.0, 0.0, np.where(lam <= lambda_ofl, 0.33 * np.exp(6.6 * (np.minimum(lam, lambda_ofl) - 1.0)), 4.6244))
    return f, df


def f_active(lam, lambda_ofl=1.4):
    """Eq. 3.49 and its derivative: -25/(4 l^2) lambda^2 + 25/(2 l) lambda - 5.25 on [0.6 l, 1.4 l], else 0."""
    lam = np.asarray(lam, dtype=float)
    L = lambda_ofl
    inside = (lam >= 0.6 * L) & (lam <= 1.4 * L)
    f = np.where(inside, -25.0 / (4 * L * L) * lam**2 + 25.0 / (2 * L) * lam - 5.25, 0.0)
    df = np.where(inside, -25.0 / (2 * L * L) * lam + 25.0 / (2 * L), 0.0)
    return f, df


def fibre_stress(mat: MuscleMaterial, lam, A1, A2):
    """The fibre Cauchy stress of eqs. 3.50-3.52, the one place it is written in Python:
    (sigma_f, d sigma_f / d lambda, its active part A2/A2max sigma_active f_active).

    sigma_f = (A1 + A2)/crossbridges_total sigma_passive f_passive(lambda) + A2/A2max sigma_active f_active(lambda).
    The C kernel (codegen/material.py) derives the same law symbolically; a test compares the two."""
    fp, dfp = f_passive(lam, mat.lambda_ofl)
    fa, dfa = f_active(lam, mat.lambda_ofl)
    cp = (np.asarray(A1) + np.asarray(A2)) / mat.crossbridges_total * mat.sigma_passive
    ca = np.asarray(A2) / mat.A2_max * mat.sigma_active
    return cp * fp + ca * fa, cp * dfp + ca * dfa, ca * fa


def _inv3(M):
    return np.linalg.inv(M)


_VOIGT = ((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (0, 2))
_V_INDEX = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2]])


def generated_kernel():
    """The sympy-derived C kernel of the law (``myoforge.runtime._material``), or None if it was not built."""
    try:
        from . import _material
    except ImportError:
        return None
    return _material


def material_response(mat: MuscleMaterial, F, p, a0, A1, A2, backend: str = "auto"):
    """S (..., 3, 3), the tangent CC = 2 dS/dC (..., 3, 3, 3, 3), dS/dp (..., 3, 3), fibre stretch and stress.

    Arrays broadcast over leading axes (elements, quadrature points).  ``backend``: ``"c"`` (the kernel
    generated from the symbolic law by codegen/material.py at package build), ``"numpy"`` (the same law
    written out by hand, below) or ``"auto"`` (C where built)."""
    if backend not in ("auto", "c", "numpy"):
        raise ValueError(f"backend must be auto, c or numpy, got {backend!r}")
    kern = generated_kernel() if backend != "numpy" else None
    if backend == "c" and kern is None:
        raise ValueError("the generated material kernel (myoforge.runtime._material) was not built")
    if kern is not None:
        return _material_c(kern, mat, F, p, a0, A1, A2)
    return _material_numpy(mat, F, p, a0, A1, A2)


def _material_c(kern, mat, F, p, a0, A1, A2):
    shape = np.broadcast_shapes(F.shape[:-2], np.shape(p), a0.shape[:-1], np.shape(A1), np.shape(A2))
    F = np.broadcast_to(F, shape + (3, 3))
    C = np.einsum("...kI,...kJ->...IJ", F, F)
    C6 = np.ascontiguousarray(np.stack([C[..., i, j] for i, j in _VOIGT], -1).reshape(-1, 6))
    flat = lambda a: np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=float), shape).ravel())  # noqa: E731
    prm = np.array([mat.c1, mat.c2, mat.sigma_passive, mat.sigma_active, mat.lambda_ofl, mat.A2_max,
                    mat.crossbridges_total])
    a = np.ascontiguousarray(np.broadcast_to(a0, shape + (3,)).reshape(-1, 3))
    S6, CC6 = kern.thesis(C6, flat(p), a, flat(A1), flat(A2), prm)
    S = S6[:, _V_INDEX].reshape(shape + (3, 3))
    CC = CC6[:, _V_INDEX][:, :, :, _V_INDEX].reshape(shape + (3, 3, 3, 3))
    J = np.linalg.det(F)
    Ci = np.linalg.inv(C)
    lam = np.sqrt(np.einsum("...I,...IJ,...J->...", a0, C, a0))
    sig = fibre_stress(mat, lam, A1, A2)[0]
    return S, CC, -J[..., None, None] * Ci, lam, sig


def _material_numpy(mat: MuscleMaterial, F, p, a0, A1, A2):
    I = np.eye(3)
    C = np.einsum("...kI,...kJ->...IJ", F, F)
    Ci = _inv3(C)
    J = np.linalg.det(F)
    I1 = np.trace(C, axis1=-2, axis2=-1)
    lam2 = np.einsum("...I,...IJ,...J->...", a0, C, a0)
    lam = np.sqrt(lam2)
    sig, dsig, _ = fibre_stress(mat, lam, A1, A2)
    aa = np.einsum("...I,...J->...IJ", a0, a0)
    g = J * sig / lam2
    S = (2 * mat.c1 + 2 * mat.c2 * I1)[..., None, None] * I - 2 * mat.c2 * C \
        - (p * J)[..., None, None] * Ci + g[..., None, None] * aa
    dS_dp = -J[..., None, None] * Ci
    # tangent 2 dS/dC
    II = np.einsum("IJ,KL->IJKL", I, I)
    Isym = 0.5 * (np.einsum("IK,JL->IJKL", I, I) + np.einsum("IL,JK->IJKL", I, I))
    CC = 4 * mat.c2 * (II - Isym)
    CiCi = np.einsum("...IJ,...KL->...IJKL", Ci, Ci)
    Cdev = np.einsum("...IK,...JL->...IJKL", Ci, Ci) + np.einsum("...IL,...JK->...IJKL", Ci, Ci)
    CC = CC + (-p * J)[..., None, None, None, None] * (CiCi - Cdev)
    # fibre: g(lam2, J) a0 a0;  2 dg/dC = 2 dg/dlam2 a0 a0 + dg/dJ J Ci
    dg_dlam2 = J * (lam * dsig - 2 * sig) / (2 * lam2 * lam2)
    dg_dJ = sig / lam2
    CC = CC + (2 * dg_dlam2)[..., None, None, None, None] * np.einsum("...IJ,...KL->...IJKL", aa, aa) \
        + (dg_dJ * J)[..., None, None, None, None] * np.einsum("...IJ,...KL->...IJKL", aa, Ci)
    return S, CC, dS_dp, lam, sig


# -- the problem ---------------------------------------------------------------

@dataclass
class Solution:
    u: np.ndarray            # (n_nodes, 3)
    p: np.ndarray            # (n_pressure,)
    newton_residuals: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)


class Mechanics:
    """The Q2/Q1 problem on a :class:`HexMesh` with a :class:`MuscleMaterial`.

    ``fibre``: (ne, nq, 3) directions at the quadrature points, a (3,) vector for all, a function
    of the reference positions (m, 3) -> (m, 3), or ``"xi1"`` (the element's xi_1 direction, as the
    thesis); normalised here.  A_1 and A_2 are (ne, nq) arrays (or
    scalars) set with :meth:`set_activation`."""

    def __init__(self, mesh: HexMesh, material: MuscleMaterial, fibre="xi1", backend: str = "auto"):
        self.mesh = mesh
        self.material = material
        self.backend = backend
        bad_nodes = np.flatnonzero(~np.isfinite(np.asarray(mesh.nodes, dtype=float)).all(axis=1))
        if bad_nodes.size:
            raise ValueError(f"mesh node(s) {', '.join(map(str, bad_nodes[:10]))} have non-finite coordinates")
        pts, w = gauss_points()
        self.N2, dN2 = tensor_basis(pts, 2)
        self.N1, _ = tensor_basis(pts, 1)
        Xe = mesh.nodes[mesh.elements]  # (ne, 27, 3)
        Jac = np.einsum("eaI,qaj->eqIj", Xe, dN2)  # dX_I/dxi_j
        det = np.linalg.det(Jac)
        if np.any(det <= 0):
            bad = int(np.argmax((det <= 0).any(axis=1)))
            raise ValueError(f"element {bad} is inverted or degenerate (det dX/dxi <= 0 at a Gauss point)")
        Jinv = np.linalg.inv(Jac)  # dxi_j/dX_I
        self.G = np.einsum("qaj,eqjI->eqaI", dN2, Jinv)  # dN_a/dX_I  (ne, nq, 27, 3)
        self.wdet = det * w  # (ne, nq)
        self.volume = float(self.wdet.sum())
        ne, nq = det.shape
        self.points = np.einsum("qa,eaI->eqI", self.N2, Xe)  # reference positions of the Gauss points
        if isinstance(fibre, str) and fibre == "xi1":
            a = Jac[..., 0]
        elif callable(fibre):
            a = np.asarray(fibre(self.points.reshape(-1, 3)), dtype=float).reshape(ne, nq, 3)
        else:
            a = np.broadcast_to(np.asarray(fibre, dtype=float), (ne, nq, 3))
        length = np.linalg.norm(a, axis=-1, keepdims=True)
        if not (np.isfinite(length).all() and (length > 0).all()):
            bad = int(np.argmax(~(np.isfinite(length) & (length > 0)).reshape(ne, -1).all(axis=1)))
            raise ValueError(f"the fibre direction is zero or not finite in element {bad} (a zero-length fibre "
                             "direction has no stress to carry)")
        self.a0 = a / length
        self.A1 = np.zeros((ne, nq))
        self.A2 = np.zeros((ne, nq))
        self.n_u = 3 * mesh.n_nodes
        self.n = self.n_u + mesh.n_pressure
        self._pattern()
        self._loads = []  # surface pressures: (elements, basis values, d/ds, d/dt, weights * sign, value)
        self._load_scale = 1.0

    def set_activation(self, A1, A2):
        ne, nq = self.wdet.shape
        self.A1 = np.broadcast_to(np.asarray(A1, dtype=float), (ne, nq)).copy()
        self.A2 = np.broadcast_to(np.asarray(A2, dtype=float), (ne, nq)).copy()

    # degrees of freedom: u of node a, component i -> 3a + i; p of pressure node b -> n_u + b
    def _element_dofs(self):
        m = self.mesh
        du = (3 * m.elements[:, :, None] + np.arange(3)).reshape(len(m.elements), 81)
        dp = self.n_u + m.corners
        return np.concatenate([du, dp], axis=1)  # (ne, 89)

    def _pattern(self):
        dofs = self._element_dofs()
        ne, nd = dofs.shape
        rows = np.repeat(dofs, nd, axis=1).ravel()
        cols = np.tile(dofs, (1, nd)).ravel()
        key = rows.astype(np.int64) * self.n + cols
        uniq, inv = np.unique(key, return_inverse=True)
        self._slot = inv
        self._rows = (uniq // self.n).astype(np.int32)
        self._cols = (uniq % self.n).astype(np.int32)
        # the keys are sorted, so (cols, indptr) is the CSR structure, fixed for every assembly
        self._indptr = np.r_[0, np.cumsum(np.bincount(self._rows, minlength=self.n))].astype(np.int32)
        self._dofs = dofs

    def _free_block(self, free):
        """The CSC structure of K[free][:, free] and, per stored entry, its position in K.data: the
        Newton iterations then fill it with one gather instead of slicing K twice."""
        nnz = len(self._cols)
        pos = sps.csr_matrix((np.arange(1, nnz + 1, dtype=float), self._cols, self._indptr), shape=(self.n, self.n))
        block = pos[free][:, free].tocsc()
        return block, block.data.astype(np.int64) - 1

    def _fields(self, u, p):
        m = self.mesh
        ue = u[m.elements]  # (ne, 27, 3)
        F = np.eye(3) + np.einsum("eai,eqaJ->eqiJ", ue, self.G)
        pq = np.einsum("qb,eb->eq", self.N1, p[m.corners])
        return F, pq

    # the six faces of the reference hexahedron: (fixed axis, its value); (s, t) are the next two axes cyclically
    _FACES = [(0, 0.0), (0, 1.0), (1, 0.0), (1, 1.0), (2, 0.0), (2, 1.0)]

    def faces_where(self, predicate):
        """(elements, local face ids) of the element faces whose 9 nodes all satisfy ``predicate(X)``."""
        on = predicate(self.mesh.nodes)
        el, fid = [], []
        for f, (axis, value) in enumerate(self._FACES):
            idx = [i + 3 * j + 9 * k for k in range(3) for j in range(3) for i in range(3)
                   if (i, j, k)[axis] == 2 * value]
            hit = np.nonzero(on[self.mesh.elements[:, idx]].all(axis=1))[0]
            el.append(hit)
            fid.append(np.full(len(hit), f))
        return np.concatenate(el), np.concatenate(fid)

    def add_surface_pressure(self, faces, value: float):
        """A pressure ``value`` [MPa] on element faces (from :meth:`faces_where`), acting on the deformed
        surface against its outward normal (positive pushes into the body; eq. 3.53 with t = -p n).
        It is a follower load, with its tangent; ramped with the load steps."""
        if not np.isfinite(value):
            raise ValueError(f"a surface pressure must be finite, got {value!r}")
        elements, fids = faces
        g, gw = GAUSS3_X, GAUSS3_W
        for f in np.unique(fids):
            axis, val = self._FACES[int(f)]
            sa, ta = (axis + 1) % 3, (axis + 2) % 3
            pts = np.zeros((9, 3))
            w = np.zeros(9)
            for q, (a, b) in enumerate([(a, b) for b in range(3) for a in range(3)]):
                pts[q, axis], pts[q, sa], pts[q, ta] = val, g[a], g[b]
                w[q] = gw[a] * gw[b]
            N, dN = tensor_basis(pts, 2)
            sign = 1.0 if val == 1.0 else -1.0
            self._loads.append((elements[fids == f], N, dN[:, :, sa], dN[:, :, ta], sign * w, float(value)))

    def _surface_loads(self, u, tangent):
        """External-load part of R_u (added) and its (ne_loaded, 81, 81) tangent blocks by element."""
        m = self.mesh
        out_R = np.zeros((m.n_nodes, 3))
        blocks = []
        eps = np.zeros((3, 3, 3))
        eps[0, 1, 2] = eps[1, 2, 0] = eps[2, 0, 1] = 1.0
        eps[0, 2, 1] = eps[2, 1, 0] = eps[1, 0, 2] = -1.0
        for elements, N, Ns, Nt, w, value in self._loads:
            pv = value * self._load_scale
            x = (m.nodes + u)[m.elements[elements]]  # (nf, 27, 3)
            xs = np.einsum("qa,fai->fqi", Ns, x)
            xt = np.einsum("qa,fai->fqi", Nt, x)
            nda = np.cross(xs, xt)  # outward normal times the area element (with the sign in w)
            Re = pv * np.einsum("q,qa,fqi->fai", w, N, nda)
            np.add.at(out_R, m.elements[elements], Re)
            if tangent:
                # d(xs x xt)_i/du_{b m} = eps_imk Ns_b xt_k + eps_ijm xs_j Nt_b
                K = pv * (np.einsum("q,qa,imk,fqk,qb->faibm", w, N, eps, xt, Ns, optimize=True)
                          + np.einsum("q,qa,ijm,fqj,qb->faibm", w, N, eps, xs, Nt, optimize=True))
                blocks.append((elements, K.reshape(len(elements), 81, 81)))
        return out_R, blocks

    def residual(self, u, p, tangent=False):
        """(R_u (n_nodes, 3), R_p (n_pressure,)) and, with ``tangent``, the sparse Jacobian (n, n)."""
        m = self.mesh
        F, pq = self._fields(u, p)
        J = np.linalg.det(F)
        if np.any(J <= 0):
            raise IntegrationError("the deformation inverted an element (det F <= 0 at a Gauss point)")
        S, CC, dS_dp, lam, _ = material_response(self.material, F, pq, self.a0, self.A1, self.A2, self.backend)
        P = np.einsum("eqiI,eqIJ->eqiJ", F, S, optimize=True)
        w = self.wdet
        Ru_e = np.einsum("eq,eqiJ,eqaJ->eai", w, P, self.G, optimize=True)
        Rp_e = -np.einsum("eq,qb,eq->eb", w, self.N1, J - 1.0, optimize=True)
        Ru = np.zeros((m.n_nodes, 3))
        np.add.at(Ru, m.elements, Ru_e)
        Rp = np.zeros(m.n_pressure)
        np.add.at(Rp, m.corners, Rp_e)
        if self._loads:
            R_ext, load_blocks = self._surface_loads(u, tangent)
            Ru += R_ext
        if not tangent:
            return Ru, Rp
        # dP_iJ/dF_kL = delta_ik S_JL + F_iI CC_IJKL F_kK   (CC = 2 dS/dC, minor-symmetric)
        A = np.einsum("ik,eqJL->eqiJkL", np.eye(3), S, optimize=True) \
            + np.einsum("eqiI,eqIJKL,eqkK->eqiJkL", F, CC, F, optimize=True)
        GA = np.einsum("eq,eqaJ,eqiJkL->eqaikL", w, self.G, A, optimize=True)
        Kuu = np.einsum("eqaikL,eqbL->eaikb", GA, self.G, optimize=True)  # (ne, 27, 3, 3, 27)
        Kuu = Kuu.transpose(0, 1, 2, 4, 3).reshape(-1, 81, 81)
        # dP/dp = F dS/dp;  K_up[a i, b] = int (dP_iJ/dp) dN_a/dX_J Np_b
        dP_dp = np.einsum("eqiI,eqIJ->eqiJ", F, dS_dp, optimize=True)
        Kup = np.einsum("eq,eqiJ,eqaJ,qb->eaib", w, dP_dp, self.G, self.N1, optimize=True).reshape(-1, 81, 8)
        # R_p = -int Np (J - 1):  dJ/dF_kL = J F^-T_kL
        FiT = np.linalg.inv(F).transpose(0, 1, 3, 2)
        Kpu = -np.einsum("eq,qb,eq,eqkL,eqaL->ebak", w, self.N1, J, FiT, self.G, optimize=True).reshape(-1, 8, 81)
        ne = len(m.elements)
        Ke = np.zeros((ne, 89, 89))
        Ke[:, :81, :81] = Kuu
        Ke[:, :81, 81:] = Kup
        Ke[:, 81:, :81] = Kpu
        if self._loads:
            for elements, Kb in load_blocks:
                np.add.at(Ke, (elements, slice(0, 81), slice(0, 81)), Kb)
        data = np.bincount(self._slot, weights=Ke.ravel(), minlength=len(self._rows))
        K = sps.csr_matrix((data, self._cols, self._indptr), shape=(self.n, self.n))
        return Ru, Rp, K

    # -- boundary conditions and Newton --------------------------------------------
    def nodes_where(self, predicate):
        """Indices of nodes whose reference position X (n, 3) satisfies ``predicate(X)`` (a boolean array)."""
        return np.nonzero(predicate(self.mesh.nodes))[0]

    def force_scale(self) -> float:
        """A nodal force of this problem (N): the material's largest stress (MPa) on a mean element face (mm^2),
        the floor of Newton's convergence test."""
        mat = self.material
        stress = max(abs(mat.c1), abs(mat.c2), abs(mat.sigma_active), abs(mat.sigma_passive))
        face = (self.volume / len(self.mesh.elements)) ** (2.0 / 3.0)
        return max(stress * face, 1e-300)

    def solve(self, fixed, u0=None, p0=None, load_steps: int = 1, tol: float = 1e-9, max_newton: int = 25,
              activation_ramp: bool = True, verbose: bool = False) -> Solution:
        """Static equilibrium with prescribed displacements.

        ``fixed``: a list of (node indices, component, value or array) prescribed u components (ramped
        over ``load_steps`` from the start, with the surface pressures, and with the activation if
        ``activation_ramp``).
        Newton with the consistent tangent and backtracking on the residual norm; converged when
        the free residual's max norm is below ``tol`` times the problem's scale: the larger of the first
        residual and :meth:`force_scale` (a nodal force of the material's largest stress on an element's face),
        so that the same ``tol`` means the same accuracy in any units and at any size; ``tol`` may be at most
        :data:`MAX_TOL` (a looser one leaves the equilibrium unsolved rather than approximated)."""
        m = self.mesh
        if int(load_steps) != load_steps or load_steps < 1:
            raise ValueError(f"load_steps must be a positive integer, got {load_steps!r}")
        if not (np.isfinite(tol) and 0 < tol <= MAX_TOL) or int(max_newton) != max_newton or max_newton < 1:
            raise ValueError(f"tol must lie in (0, {MAX_TOL:g}] (relative to the problem's force scale) and max_newton "
                             f"be a positive integer, got {tol!r}, {max_newton!r}")
        u = np.zeros((m.n_nodes, 3)) if u0 is None else np.array(u0, dtype=float)
        p = np.zeros(m.n_pressure) if p0 is None else np.array(p0, dtype=float)
        if u.shape != (m.n_nodes, 3) or p.shape != (m.n_pressure,):
            raise ValueError(f"u0 must have shape ({m.n_nodes}, 3) and p0 ({m.n_pressure},)")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(p))):
            raise ValueError("u0 and p0 must be finite")
        if not (np.all(np.isfinite(self.A1)) and np.all(np.isfinite(self.A2))):
            raise ValueError("the activation (A_1, A_2) has non-finite values")
        dof_fixed, target = [], []
        for nodes, comp, value in fixed:
            nodes = np.asarray(nodes, dtype=np.int64)
            if comp not in (0, 1, 2):
                raise ValueError(f"a prescribed displacement component must be 0, 1 or 2 (x, y, z), got {comp!r}")
            if nodes.size and (nodes.min() < 0 or nodes.max() >= m.n_nodes):
                raise ValueError(f"prescribed node indices must be in [0, {m.n_nodes}), got {nodes.min()}..{nodes.max()}")
            value = np.asarray(value, dtype=float)
            if not np.all(np.isfinite(value)):
                raise ValueError(f"prescribed displacements (component {comp}) must be finite")
            dof_fixed.append(3 * nodes + comp)
            target.append(np.broadcast_to(value, nodes.shape))
        dof_fixed = np.concatenate(dof_fixed) if dof_fixed else np.zeros(0, np.int64)
        target = np.concatenate(target) if target else np.zeros(0)
        dof_fixed, first = np.unique(dof_fixed, return_index=True)
        target = target[first]
        free = np.setdiff1d(np.arange(self.n), dof_fixed)
        block, take = self._free_block(free)
        start = u.ravel()[dof_fixed].copy()
        A1_full, A2_full = self.A1.copy(), self.A2.copy()
        history = []
        stats = {"assembly_seconds": 0.0, "solve_seconds": 0.0, "newton_iterations": 0, "per_step": []}
        try:
            for step in range(1, load_steps + 1):
                s = step / load_steps
                if activation_ramp:
                    self.A1, self.A2 = s * A1_full, s * A2_full
                self._load_scale = s
                x = np.concatenate([u.ravel(), p])
                x[dof_fixed] = start + s * (target - start)
                it, r0 = 0, None
                t0 = _time.perf_counter()
                R, K = self._free_residual(x, free, tangent=True)
                stats["assembly_seconds"] += _time.perf_counter() - t0
                while True:
                    rn = float(np.max(np.abs(R))) if R.size else 0.0
                    history.append(rn)
                    if r0 is None:
                        r0 = max(rn, self.force_scale())
                    if verbose:
                        print(f"load step {step}/{load_steps} Newton {it}: |R| = {rn:.3e}")
                    if rn <= tol * r0:
                        break
                    if it >= max_newton:
                        raise IntegrationError(f"Newton did not converge in load step {step} "
                                               f"(|R| = {rn:.3e} after {it} iterations)")
                    t0 = _time.perf_counter()
                    Kff = sps.csc_matrix((K.data[take], block.indices, block.indptr), shape=block.shape)
                    try:
                        dx = splu(Kff, permc_spec="COLAMD", diag_pivot_thresh=0.1,
                                  options={"SymmetricMode": True}).solve(-R)
                    except RuntimeError as exc:  # SuperLU: "Factor is exactly singular"
                        raise IntegrationError(f"the tangent of load step {step} is singular at Newton iteration {it} "
                                               f"({exc}): the body is not held against a rigid motion, or a part "
                                               "of the mesh carries no stiffness") from None
                    stats["solve_seconds"] += _time.perf_counter() - t0
                    # backtracking: the first step length that reduces |R| (the residual and tangent there are
                    # the next iteration's, so a full step costs one assembly)
                    lam, accepted = 1.0, None
                    t0 = _time.perf_counter()
                    for _ in range(8):
                        xt = x.copy()
                        xt[free] += lam * dx
                        try:
                            Rt, Kt = self._free_residual(xt, free, tangent=True)
                            if np.max(np.abs(Rt)) < rn or lam < 0.01:
                                accepted = (xt, Rt, Kt)
                                break
                        except IntegrationError:
                            pass
                        lam *= 0.5
                    stats["assembly_seconds"] += _time.perf_counter() - t0
                    if accepted is None:
                        raise IntegrationError(f"Newton step in load step {step} inverts elements at every "
                                               f"step length tried; use more load_steps")
                    x, R, K = accepted
                    it += 1
                    stats["newton_iterations"] += 1
                stats["per_step"].append(it)
                u, p = x[:self.n_u].reshape(-1, 3).copy(), x[self.n_u:].copy()
        finally:
            self.A1, self.A2 = A1_full, A2_full
            self._load_scale = 1.0
        return Solution(u, p, history, stats)

    def _free_residual(self, x, free, tangent=False):
        out = self.residual(x[:self.n_u].reshape(-1, 3), x[self.n_u:], tangent=tangent)
        R = np.concatenate([out[0].ravel(), out[1]])[free]
        return (R, out[2]) if tangent else R

    def quasi_static_series(self, activations, fixed, reaction_nodes, load_steps: int = 1, progress: bool = False,
                            **options):
        """Solve for each (A_1, A_2) of ``activations`` in turn, each from the previous solution; returns
        (reaction forces (m, 3) on ``reaction_nodes``, the last :class:`Solution`).

        If a step fails, the :class:`SeriesError` raised carries what was solved before it
        (``.forces``, ``.solution``, ``.step``), so the work is not lost."""
        u = p = None
        forces, sol = [], None
        activations = list(activations)
        reporter = Progress("mechanics", len(activations), "steps", enabled=progress)
        for i, (A1, A2) in enumerate(activations):
            self.set_activation(A1, A2)
            try:
                sol_i = self.solve(fixed, u0=u, p0=p, load_steps=load_steps, activation_ramp=False, **options)
            except (IntegrationError, ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
                raise SeriesError(f"step {i} of {len(activations)} of the quasi-static series failed ({exc}); "
                                  f"the {i} steps before it are in .forces and .solution", np.array(forces), sol,
                                  i) from exc
            sol = sol_i
            u, p = sol.u, sol.p
            forces.append(self.reaction_force(u, p, reaction_nodes))
            reporter.update(i + 1)
        reporter.close()
        return np.array(forces), sol

    def write_vtu(self, path, u=None, p=None):
        """Reference mesh with displacement, pressure (at the corner nodes, interpolated to all nodes),
        and per-element means of the fibre stretch, the fibre Cauchy stress sigma_f and its active part,
        for ParaView (:mod:`.vtk`)."""
        from .vtk import write_hex27

        m = self.mesh
        u = np.zeros((m.n_nodes, 3)) if u is None else u
        p = np.zeros(m.n_pressure) if p is None else p
        F, pq = self._fields(u, p)
        _, _, _, lam, sig = material_response(self.material, F, pq, self.a0, self.A1, self.A2)
        # pressure at every node: Q1 interpolation at the element's 27 local node positions
        local = np.array([[i / 2, j / 2, k / 2] for k in range(3) for j in range(3) for i in range(3)])
        N1n, _ = tensor_basis(local, 1)
        p_node = np.zeros(m.n_nodes)
        p_node[m.elements] = np.einsum("ab,eb->ea", N1n, p[m.corners])
        w = self.wdet / self.wdet.sum(axis=1, keepdims=True)
        active = fibre_stress(self.material, lam, self.A1, self.A2)[2]
        cell_data = {"fibre_stretch": np.sum(w * lam, axis=1), "fibre_stress": np.sum(w * sig, axis=1),
                     "active_stress": np.sum(w * active, axis=1)}
        if m.labels is not None:
            cell_data["label"] = np.asarray(m.labels)
        write_hex27(path, m.nodes, m.elements, {"displacement": u, "pressure": p_node}, cell_data)

    def reaction_force(self, u, p, nodes):
        """The vector sum of the residual (internal force) at the given constrained nodes, i.e. the
        force the supports exert on the body there (the thesis' muscle force on a fixed face)."""
        Ru, _ = self.residual(u, p)
        return Ru[np.asarray(nodes)].sum(axis=0)
