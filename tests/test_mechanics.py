"""Q2/Q1 incompressible finite elasticity against closed-form solutions, finite differences and invariances."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from myoforge.runtime.mechanics import (Mechanics, MuscleMaterial, box_mesh, f_active, f_passive, gauss_points,
                                        tensor_basis)

MAT = MuscleMaterial(c1=2.0, c2=3.0, A2_max=1.0)


def _faces(m, size=(1.0, 1.0, 1.0)):
    X = m.mesh.nodes
    e = 1e-9
    return {"x0": np.nonzero(X[:, 0] < e)[0], "x1": np.nonzero(X[:, 0] > size[0] - e)[0],
            "y0": np.nonzero(X[:, 1] < e)[0], "z0": np.nonzero(X[:, 2] < e)[0]}


def _uniaxial_exact(mat, lam, sig_f=0.0):
    """Homogeneous incompressible stretch lam along x, free lateral faces: (p, S11, lateral stretch)."""
    I1 = lam**2 + 2 / lam
    C22 = 1 / lam
    p = C22 * (2 * mat.c1 + 2 * mat.c2 * (I1 - C22))
    S11 = 2 * mat.c1 + 2 * mat.c2 * (I1 - lam**2) - p / lam**2 + sig_f / lam**2
    return p, S11, 1 / np.sqrt(lam)


def test_bases_partition_unity_and_integrate():
    pts, w = gauss_points()
    for order in (1, 2):
        N, dN = tensor_basis(pts, order)
        assert np.allclose(N.sum(axis=1), 1.0) and np.allclose(dN.sum(axis=1), 0.0)
    assert np.isclose(w.sum(), 1.0)
    # 3-point Gauss integrates x^5 exactly on [0, 1]
    assert np.isclose(np.sum(w * pts[:, 0] ** 5), 1 / 6)


def test_force_length_functions():
    L = 1.4
    fa, _ = f_active(np.array([0.6 * L, L, 1.4 * L, 0.5, 2.1]), L)
    assert np.allclose(fa, [0.0, 1.0, 0.0, 0.0, 0.0], atol=1e-12)
    assert np.isclose(f_active(1.0, L)[0], -25 / (4 * L * L) + 25 / (2 * L) - 5.25)
    fp, _ = f_passive(np.array([0.8, 1.0, 1.2]), L)
    assert np.allclose(fp, [0.0, 0.0, 0.05 * (np.exp(6.6 * 0.2) - 1)])
    # continuity of eq. 3.48 at lambda_ofl: the printed coefficients are rounded, so they meet to 1e-4
    below, _ = f_passive(L - 1e-12, L)
    above, _ = f_passive(L + 1e-12, L)
    assert abs(below - above) < 2e-4, (below, above)
    for f in (f_active, f_passive):  # the derivatives against central differences
        lam = np.array([0.9, 1.1, 1.3, 1.5, 1.7])
        h = 1e-6
        num = (f(lam + h, L)[0] - f(lam - h, L)[0]) / (2 * h)
        assert np.allclose(f(lam, L)[1], num, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("lam", [1.3, 0.8])
def test_uniaxial_stretch_matches_closed_form(lam):
    m = Mechanics(box_mesh(shape=(2, 2, 2)), MAT, fibre=(1, 0, 0))
    f = _faces(m)
    sol = m.solve([(f["x0"], 0, 0.0), (f["x1"], 0, lam - 1), (f["y0"], 1, 0.0), (f["z0"], 2, 0.0)], load_steps=3)
    p, S11, lat = _uniaxial_exact(MAT, lam)
    X = m.mesh.nodes
    exact_u = X * np.array([lam - 1, lat - 1, lat - 1])
    assert np.max(np.abs(sol.u - exact_u)) < 1e-10
    assert np.max(np.abs(sol.p - p)) < 1e-9 * abs(p)
    force = m.reaction_force(sol.u, sol.p, f["x1"])
    assert np.isclose(force[0], lam * S11 * 1.0, rtol=1e-10) and np.allclose(force[1:], 0.0, atol=1e-10)
    assert np.allclose(m.reaction_force(sol.u, sol.p, f["x0"])[0], -force[0], rtol=1e-10)


def test_newton_converges_quadratically():
    m = Mechanics(box_mesh(shape=(2, 2, 2)), MAT, fibre=(1, 0, 0))
    f = _faces(m)
    sol = m.solve([(f["x0"], 0, 0.0), (f["x1"], 0, 0.2), (f["y0"], 1, 0.0), (f["z0"], 2, 0.0)], load_steps=1)
    r = np.array(sol.newton_residuals)
    k = int(np.argmax(r < 1e-3))  # once in the basin: r_{k+1} <= C r_k^2
    assert r[k + 1] < 50 * r[k] ** 2 and r[k + 1] < 1e-6, r


def _distort(X):
    s = np.sin(np.pi * X[:, 0]) * np.sin(np.pi * X[:, 1]) * np.sin(np.pi * X[:, 2])
    return X + 0.12 * s[:, None] * np.array([1.0, -0.7, 0.5])


def test_patch_test_on_a_distorted_mesh():
    """Interior nodes moved off the grid, boundary planar: the homogeneous solution is still exact."""
    mesh = box_mesh(shape=(2, 2, 2), mapping=_distort)
    m = Mechanics(mesh, MAT, fibre=(1, 0, 0))
    f = _faces(m)
    lam = 1.25
    sol = m.solve([(f["x0"], 0, 0.0), (f["x1"], 0, lam - 1), (f["y0"], 1, 0.0), (f["z0"], 2, 0.0)], load_steps=2)
    p, S11, lat = _uniaxial_exact(MAT, lam)
    assert np.max(np.abs(sol.u - mesh.nodes * np.array([lam - 1, lat - 1, lat - 1]))) < 1e-10
    assert np.max(np.abs(sol.p - p)) < 1e-9 * p
    assert np.isclose(m.reaction_force(sol.u, sol.p, f["x1"])[0], lam * S11, rtol=1e-9)


def _random_state(m, seed=3, scale=0.05):
    rng = np.random.default_rng(seed)
    u = scale * rng.standard_normal((m.mesh.n_nodes, 3))
    p = 0.5 * rng.standard_normal(m.mesh.n_pressure)
    return u, p


def _activated(mesh):
    m = Mechanics(mesh, MAT, fibre="xi1")
    rng = np.random.default_rng(5)
    m.set_activation(rng.uniform(20, 60, m.wdet.shape), rng.uniform(0.2, 1.0, m.wdet.shape))
    return m


def test_residual_is_objective():
    """A rigid rotation of the deformed body rotates R_u and leaves R_p unchanged."""
    mesh = box_mesh(shape=(2, 1, 1), size=(2.0, 1.0, 1.0), mapping=_distort)
    m = _activated(mesh)
    u, p = _random_state(m)
    u[:, 0] += 0.2 * mesh.nodes[:, 0]  # stretch the fibres into the passive range
    th = 0.7
    Q = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]]) @ \
        np.array([[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    x = mesh.nodes + u
    u_rot = x @ Q.T - mesh.nodes
    Ru, Rp = m.residual(u, p)
    Ru2, Rp2 = m.residual(u_rot, p)
    assert np.allclose(Ru2, Ru @ Q.T, atol=1e-11 * np.abs(Ru).max())
    assert np.allclose(Rp2, Rp, atol=1e-12)


def test_tangent_taylor_test():
    """|R(x + e d) - R(x) - e K d| = O(e^2), with active and passive fibre stress on a skewed mesh."""
    mesh = box_mesh(shape=(2, 1, 1), size=(2.0, 1.0, 1.0), mapping=lambda X: X + 0.3 * X[:, [1]] * [1, 0, 0])
    m = _activated(mesh)
    u, p = _random_state(m, scale=0.03)
    u[:, 0] += 0.15 * mesh.nodes[:, 0]
    Ru, Rp, K = m.residual(u, p, tangent=True)
    R0 = np.concatenate([Ru.ravel(), Rp])
    rng = np.random.default_rng(11)
    d = rng.standard_normal(m.n)
    errs, eps = [], [1e-2 / 2**k for k in range(5)]
    for e in eps:
        x = np.concatenate([u.ravel(), p]) + e * d
        R = np.concatenate([a.ravel() for a in m.residual(x[:m.n_u].reshape(-1, 3), x[m.n_u:])])
        errs.append(np.linalg.norm(R - R0 - e * (K @ d)))
    slope = np.polyfit(np.log(eps), np.log(errs), 1)[0]
    assert abs(slope - 2.0) < 0.1, (slope, errs)
    # the state exercises the passive branch (lambda > 1) and the active curve
    F = m._fields(u, p)[0]
    lam = np.sqrt(np.einsum("eqI,eqkI,eqkJ,eqJ->eq", m.a0, F, F, m.a0))
    assert (lam > 1.0).mean() > 0.8 and lam.max() < 1.96


def test_isometric_active_block_force():
    """Both x-faces fixed, uniform A_2 = A2_max along x: the reaction equals sigma_active f_active(1) area."""
    size = (2.0, 1.0, 0.5)
    m = Mechanics(box_mesh(size=size, shape=(2, 1, 1)), MAT, fibre=(1, 0, 0))
    X = m.mesh.nodes
    ends = [np.nonzero(X[:, 0] < 1e-9)[0], np.nonzero(X[:, 0] > size[0] - 1e-9)[0]]
    fixed = [(n, c, 0.0) for n in ends for c in range(3)]
    m.set_activation(0.0, MAT.A2_max)
    sol = m.solve(fixed, load_steps=1)
    force = m.reaction_force(sol.u, sol.p, ends[1])
    area = size[1] * size[2]
    assert np.isclose(force[0], MAT.sigma_active * f_active(1.0)[0] * area, rtol=1e-10)
    m.set_activation(0.0, 0.0)
    sol0 = m.solve(fixed, load_steps=1)
    assert np.allclose(m.reaction_force(sol0.u, sol0.p, ends[1]), 0.0, atol=1e-12)


def test_free_contraction_against_the_scalar_equilibrium():
    """One end on symmetry planes, the other free: active fibres shorten the block until S11 = 0 (solved by brentq)."""
    m = Mechanics(box_mesh(shape=(2, 2, 2)), MAT, fibre=(1, 0, 0))
    f = _faces(m)
    A1, A2 = 30.0, 0.9
    m.set_activation(A1, A2)
    sol = m.solve([(f["x0"], 0, 0.0), (f["y0"], 1, 0.0), (f["z0"], 2, 0.0)], load_steps=4)

    def s11(lam):
        sig = (A1 + A2) / 140 * MAT.sigma_passive * f_passive(lam)[0] + A2 / MAT.A2_max * MAT.sigma_active * f_active(lam)[0]
        return _uniaxial_exact(MAT, lam, sig)[1]

    lam = brentq(s11, 0.85, 1.0)
    assert np.isclose(1.0 + sol.u[np.argmax(m.mesh.nodes[:, 0]), 0], lam, rtol=1e-9)


def test_inverted_element_is_reported():
    mesh = box_mesh(shape=(1, 1, 1))
    mesh.nodes[mesh.elements[0, 13]] = [2.0, 2.0, 2.0]  # the centre node far outside
    with pytest.raises(ValueError, match="inverted or degenerate"):
        Mechanics(mesh, MAT)


def _random_F(rng, n):
    F = np.eye(3) + 0.15 * rng.standard_normal((n, 3, 3))
    F[:, 0, 0] += 0.2  # stretch along the fibre into both force-length branches
    return F


BACKENDS = ["numpy", pytest.param("c", marks=pytest.mark.skipif(
    __import__("myoforge.runtime.mechanics", fromlist=["generated_kernel"]).generated_kernel() is None,
    reason="the generated material kernel was not built"))]


@pytest.mark.parametrize("backend", BACKENDS)
def test_material_tangent_against_finite_differences(backend):
    """2 dS/dC against central differences of S in F (dC = F^T dF + dF^T F), passive, active, pressure terms on."""
    from myoforge.runtime.mechanics import material_response

    rng = np.random.default_rng(2)
    n = 200
    F = _random_F(rng, n)
    a0 = rng.standard_normal((n, 3))
    a0 /= np.linalg.norm(a0, axis=1, keepdims=True)
    p, A1, A2 = rng.uniform(-1, 1, n), rng.uniform(0, 80, n), rng.uniform(0, 1, n)
    weak = MuscleMaterial(c1=0.02, c2=0.03, A2_max=1.0)  # so the fibre terms dominate
    S, CC, dS_dp, lam, _ = material_response(weak, F, p, a0, A1, A2, backend)
    dF = rng.standard_normal((n, 3, 3))
    h = 1e-6
    Sp = material_response(weak, F + h * dF, p, a0, A1, A2, backend)[0]
    Sm = material_response(weak, F - h * dF, p, a0, A1, A2, backend)[0]
    dC = np.einsum("nkI,nkJ->nIJ", F, dF) + np.einsum("nkI,nkJ->nIJ", dF, F)
    pred = 0.5 * np.einsum("nIJKL,nKL->nIJ", CC, dC)
    num = (Sp - Sm) / (2 * h)
    # away from the kinks of f_passive (lambda = 1, lambda_ofl) and f_active's support ends
    ok = (np.abs(lam - 1.0) > 1e-3) & (np.abs(lam - 1.4) > 1e-3) & (np.abs(lam - 0.84) > 1e-3) & (np.abs(lam - 1.96) > 1e-3)
    assert ok.sum() > 150
    assert np.allclose(pred[ok], num[ok], rtol=1e-6, atol=1e-8 * np.abs(num).max())
    assert np.allclose(dS_dp, (material_response(weak, F, p + h, a0, A1, A2, backend)[0] - S) / h, atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_stress_against_the_energy_and_the_cauchy_definition(backend):
    """S_iso = 2 dW/dC (W = c1 (I1-3) + c2 (I2-3)) by differences; the fibre part equals J F^-1 (sigma_f a a) F^-T."""
    from myoforge.runtime.mechanics import material_response

    rng = np.random.default_rng(4)
    n = 50
    F = _random_F(rng, n)
    a0 = np.tile([1.0, 0.0, 0.0], (n, 1))
    zero = np.zeros(n)
    S_iso = material_response(MAT, F, zero, a0, zero, zero, backend)[0]

    def W(C):
        I1 = np.trace(C, axis1=1, axis2=2)
        I2 = 0.5 * (I1**2 - np.einsum("nIJ,nJI->n", C, C))
        return MAT.c1 * (I1 - 3) + MAT.c2 * (I2 - 3)

    C = np.einsum("nkI,nkJ->nIJ", F, F)
    h = 1e-6
    num = np.zeros_like(C)
    for I in range(3):
        for Jj in range(3):
            E = np.zeros((3, 3))
            E[I, Jj] = E[Jj, I] = 0.5 if I != Jj else 1.0  # symmetric perturbation
            num[:, I, Jj] = (W(C + h * E) - W(C - h * E)) / (2 * h) * (1.0 if I == Jj else 1.0)
    assert np.allclose(S_iso, 2 * num, rtol=1e-7, atol=1e-7)
    A1, A2 = np.full(n, 40.0), np.full(n, 0.7)
    S_all, _, _, lam, sig = material_response(MAT, F, zero, a0, A1, A2, backend)
    a = np.einsum("nij,nj->ni", F, a0) / lam[:, None]
    Finv = np.linalg.inv(F)
    J = np.linalg.det(F)
    S_fibre = J[:, None, None] * np.einsum("nIi,ni,nj,nJj->nIJ", Finv, sig[:, None] * a, a, Finv)
    assert np.allclose(S_all - S_iso, S_fibre, rtol=1e-12, atol=1e-12)


def test_vtu_round_trip_and_a_read_mesh_solves(tmp_path):
    """Write a skewed block (VTK node order), read it back: same nodes and elements, positive volume,
    and the uniaxial solution on the read mesh is the closed form."""
    from myoforge.runtime.mechanics import read_mesh

    mesh = box_mesh(shape=(2, 1, 1), size=(2.0, 1.0, 1.0), mapping=_distort)
    mesh.labels = np.array([1, 2])
    m = Mechanics(mesh, MAT, fibre=(1, 0, 0))
    path = tmp_path / "block.vtu"
    m.write_vtu(path, u=0.1 * mesh.nodes, p=np.ones(mesh.n_pressure))
    back = read_mesh(path, labels="label")
    assert np.allclose(back.nodes, mesh.nodes) and np.array_equal(back.elements, mesh.elements)
    assert np.array_equal(back.labels, [1, 2])
    m2 = Mechanics(back, MAT, fibre=(1, 0, 0))
    assert np.isclose(m2.volume, 2.0)
    import meshio

    d = meshio.read(path)
    assert np.allclose(d.point_data["displacement"], 0.1 * mesh.nodes) and np.allclose(d.point_data["pressure"], 1.0)
    assert set(d.cell_data) >= {"fibre_stretch", "fibre_stress", "active_stress", "label"}


def test_read_mesh_errors(tmp_path):
    import meshio

    from myoforge.runtime.mechanics import read_mesh

    path = tmp_path / "tets.vtu"
    meshio.Mesh(np.eye(4, 3), [("tetra", np.array([[0, 1, 2, 3]]))]).write(path)
    with pytest.raises(ValueError, match="no 27-node hexahedra.*tetra"):
        read_mesh(path)
    with pytest.raises(ValueError, match="cannot read"):
        read_mesh(tmp_path / "missing.vtu")


def test_fibre_directions_from_xi1_and_from_a_field():
    skew = box_mesh(shape=(1, 1, 1), mapping=lambda X: X + 0.5 * X[:, [1]] * [0, 0, 1])
    m = Mechanics(skew, MAT)  # xi_1 is still x in this mapping
    assert np.allclose(m.a0, [1, 0, 0])
    m = Mechanics(box_mesh(shape=(1, 1, 1), mapping=lambda X: X + 0.5 * X[:, [0]] * [0, 1, 0]), MAT)
    assert np.allclose(m.a0, np.array([1, 0.5, 0]) / np.sqrt(1.25))
    m = Mechanics(box_mesh(), MAT, fibre=lambda X: np.stack([np.ones(len(X)), X[:, 0], 0 * X[:, 0]], 1))
    assert np.allclose(m.a0[..., 1] / m.a0[..., 0], m.points[..., 0])


def test_quasi_static_series_reuses_the_solution():
    size = (2.0, 1.0, 1.0)
    m = Mechanics(box_mesh(size=size, shape=(2, 1, 1)), MuscleMaterial(c1=0.05, c2=0.05, A2_max=1.0), fibre=(1, 0, 0))
    X = m.mesh.nodes
    ends = [np.nonzero(X[:, 0] < 1e-9)[0], np.nonzero(X[:, 0] > size[0] - 1e-9)[0]]
    fixed = [(ends[0], c, 0.0) for c in range(3)] + [(ends[1], c, 0.0) for c in range(3)]
    ramp = [(0.0, a * (0.5 + 0.5 * m.points[..., 0] / 2.0)) for a in (0.0, 0.5, 1.0)]
    forces, last = m.quasi_static_series(ramp, fixed, ends[1])
    assert forces.shape == (3, 3) and np.allclose(forces[0], 0.0, atol=1e-12)
    assert 0 < forces[1, 0] < forces[2, 0]
    assert np.max(np.abs(last.u)) > 1e-3  # varying A_2 along the fibres does deform the block


def test_uniform_pressure_on_every_face_is_hydrostatic():
    """Incompressible cube under pressure p_a on all faces: no deformation, p = 2 c1 + 4 c2 + p_a."""
    m = Mechanics(box_mesh(shape=(1, 1, 1)), MAT, fibre=(1, 0, 0))
    m.add_surface_pressure(m.faces_where(lambda X: np.isclose(X, 0).any(1) | np.isclose(X, 1).any(1)), 0.7)
    f = _faces(m)
    corner = m.nodes_where(lambda X: np.all(X < 1e-9, axis=1))
    sol = m.solve([(corner, 0, 0.0), (corner, 1, 0.0), (corner, 2, 0.0), (f["y0"], 0, 0.0), (f["z0"], 0, 0.0),
                   (f["z0"], 1, 0.0)], load_steps=1)
    assert np.max(np.abs(sol.u)) < 1e-10
    assert np.allclose(sol.p, 2 * MAT.c1 + 4 * MAT.c2 + 0.7, rtol=1e-10)


@pytest.mark.parametrize("p_applied", [-4.0, 3.0])
def test_follower_pressure_on_one_face_matches_the_closed_form(p_applied):
    """A negative pressure (a pull) or a push on the x = 1 face: Cauchy sigma_11 = lambda^2 S11 = -p_applied."""
    m = Mechanics(box_mesh(shape=(2, 2, 2)), MAT, fibre=(1, 0, 0))
    m.add_surface_pressure(m.faces_where(lambda X: X[:, 0] > 1 - 1e-9), p_applied)
    f = _faces(m)
    sol = m.solve([(f["x0"], 0, 0.0), (f["y0"], 1, 0.0), (f["z0"], 2, 0.0)], load_steps=4)
    lam = brentq(lambda l: l**2 * _uniaxial_exact(MAT, l)[1] + p_applied, 0.3, 3.0)
    assert np.isclose(1 + sol.u[np.argmax(m.mesh.nodes[:, 0]), 0], lam, rtol=1e-9)
    assert np.max(np.abs(sol.u - m.mesh.nodes * np.array([lam - 1, lam**-0.5 - 1, lam**-0.5 - 1]))) < 1e-9


def test_tangent_taylor_test_with_a_follower_pressure():
    mesh = box_mesh(shape=(2, 1, 1), size=(2.0, 1.0, 1.0), mapping=_distort)
    m = _activated(mesh)
    m.add_surface_pressure(m.faces_where(lambda X: X[:, 1] > 1 - 1e-9), 0.8)
    m.add_surface_pressure(m.faces_where(lambda X: X[:, 0] < 1e-9), -0.3)
    u, p = _random_state(m, scale=0.03)
    Ru, Rp, K = m.residual(u, p, tangent=True)
    R0 = np.concatenate([Ru.ravel(), Rp])
    d = np.random.default_rng(12).standard_normal(m.n)
    errs, eps = [], [1e-2 / 2**k for k in range(5)]
    for e in eps:
        x = np.concatenate([u.ravel(), p]) + e * d
        R = np.concatenate([a.ravel() for a in m.residual(x[:m.n_u].reshape(-1, 3), x[m.n_u:])])
        errs.append(np.linalg.norm(R - R0 - e * (K @ d)))
    assert abs(np.polyfit(np.log(eps), np.log(errs), 1)[0] - 2.0) < 0.1, errs


def test_generated_kernel_equals_the_hand_written_law():
    """codegen/material.py's sympy-derived C kernel against the NumPy formulas, on states in every branch."""
    from myoforge.runtime.mechanics import generated_kernel, material_response

    if generated_kernel() is None:
        pytest.skip("the generated material kernel was not built")
    rng = np.random.default_rng(9)
    n = 500
    F = np.eye(3) + 0.25 * rng.standard_normal((n, 3, 3))
    F[:, 0, 0] += rng.uniform(-0.3, 0.9, n)
    F = F[np.linalg.det(F) > 0.1]
    n = len(F)
    a0 = rng.standard_normal((n, 3))
    a0 /= np.linalg.norm(a0, axis=1, keepdims=True)
    args = (rng.uniform(-1, 1, n), a0, rng.uniform(0, 100, n), rng.uniform(0, 1.5, n))
    c = material_response(MAT, F, *args, backend="c")
    py = material_response(MAT, F, *args, backend="numpy")
    lam = c[3]
    assert (lam < 0.84).any() and ((lam > 1) & (lam < 1.4)).any() and (lam > 1.4).any()
    for a, b in zip(c, py):
        assert np.allclose(a, b, rtol=1e-11, atol=1e-11 * np.abs(b).max())


@pytest.mark.parametrize("backend", ["numpy", "auto"])
def test_fibre_stress_beyond_rest_length_against_the_closed_form(backend):
    """At lambda = 1.2 the passive term counts: sigma_f = (A1 + A2)/140 * 0.3 * 0.05 (e^{6.6*0.2} - 1)
    + A2/A2max * 0.3 * f_active(1.2), with the numbers written out (a normaliser of 14 instead of 140
    passed every test at lambda <= 1, where the passive term is zero)."""
    from myoforge.runtime.mechanics import material_response

    lam = 1.2
    F = np.diag([lam, lam ** -0.5, lam ** -0.5])[None]
    mat = MuscleMaterial(c1=0.02, c2=0.03, A2_max=10.0)
    out = material_response(mat, F, np.zeros(1), np.array([[1.0, 0.0, 0.0]]), np.array([3.0]), np.array([5.0]),
                            backend=backend)
    L = 1.4
    f_act = -25.0 / (4 * L * L) * lam ** 2 + 25.0 / (2 * L) * lam - 5.25
    expected = 8.0 / 140.0 * 0.3 * 0.05 * (np.exp(6.6 * 0.2) - 1.0) + 0.5 * 0.3 * f_act
    assert out[3][0] == pytest.approx(lam, rel=1e-12)
    assert out[4][0] == pytest.approx(expected, rel=1e-10)


def test_the_generated_material_kernel_is_built():
    """The C material law is an optional extension (a failed build leaves the NumPy law), so its tests skip
    without it; that hid an editable install that linked the law twice and dropped it.  On the platforms we
    build for it must be there."""
    from myoforge.runtime.mechanics import generated_kernel

    assert generated_kernel() is not None, ("myoforge.runtime._material is missing: the install dropped the optional "
                                            "extension; see the build log (pip install -v) for the reason")


def test_newtons_tolerance_is_bounded_and_relative_to_the_problems_scale():
    """tol = 1e300 used to run no Newton iteration at all (force at its initial value, rc 0): refused. The
    test is relative to the problem's force scale, so a stretch of a soft and of a 1000x stiffer material,
    in the same units, is solved to the same relative accuracy in the same number of iterations (with an
    absolute floor of 1 N, the soft one's first residual set the test and the stiff one's was over-solved)."""
    from myoforge.runtime.mechanics import MAX_TOL

    m = Mechanics(box_mesh(shape=(1, 1, 1)), MAT, fibre=(1, 0, 0))
    f = _faces(m)
    bc = [(f["x0"], 0, 0.0), (f["x1"], 0, 0.2), (f["y0"], 1, 0.0), (f["z0"], 2, 0.0)]
    for bad in (1e300, 1e-2, 10 * MAX_TOL, 0.0, float("nan")):
        with pytest.raises(ValueError, match="tol must lie in"):
            m.solve(bc, tol=bad)
    errors, iterations = [], []
    for scale in (1e-3, 1.0, 1e3):
        mat = MuscleMaterial(c1=2.0 * scale, c2=3.0 * scale, A2_max=1.0, sigma_active=0.3 * scale,
                             sigma_passive=0.3 * scale)
        ms = Mechanics(box_mesh(shape=(1, 1, 1)), mat, fibre=(1, 0, 0))
        sol = ms.solve(bc, tol=MAX_TOL)
        p, _, lat = _uniaxial_exact(mat, 1.2)
        errors.append(np.max(np.abs(sol.p - p)) / abs(p))
        iterations.append(sol.stats["newton_iterations"])
        assert ms.force_scale() == pytest.approx(m.force_scale() * scale)
    assert len(set(iterations)) == 1, iterations
    assert max(errors) < 1e-5 and max(errors) / min(errors) < 10, errors


def test_the_configurations_newton_tolerance_is_bounded(tmp_path):
    from myoforge.runtime.muscle import ConfigError
    from myoforge.runtime.muscle.run import load_configuration

    for tol in ("1e300", "1e-2"):
        p = tmp_path / "c.toml"
        p.write_text(f"[mechanics]\ntol = {tol}\n")
        with pytest.raises(ConfigError, match=r"\[mechanics\] tol: must be at most 1e-06"):
            load_configuration(p)


def test_a_nan_node_a_zero_fibre_or_a_nan_pressure_is_refused_naming_it():
    """These ended in SuperLU's 'Factor is exactly singular' instead of naming the input."""
    mesh = box_mesh(shape=(1, 1, 1))
    nodes = mesh.nodes.copy()
    nodes[5, 1] = np.nan
    from dataclasses import replace

    with pytest.raises(ValueError, match=r"mesh node\(s\) 5 have non-finite coordinates"):
        Mechanics(replace(mesh, nodes=nodes), MAT)
    with pytest.raises(ValueError, match="fibre direction is zero or not finite in element 0"):
        Mechanics(mesh, MAT, fibre=(0.0, 0.0, 0.0))
    m = Mechanics(mesh, MAT, fibre=(1, 0, 0))
    with pytest.raises(ValueError, match="surface pressure must be finite"):
        m.add_surface_pressure(m.faces_where(lambda X: X[:, 0] > 1 - 1e-9), float("nan"))
