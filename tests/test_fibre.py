"""The fibre runtime: each discrete operator against an independent reference, then the whole fibre.

References: closed-form heat-equation and manufactured phi_e solutions, the
matrix exponential of the semi-discrete system (scipy.linalg.expm), per-node
LSODA on the compiled kernels (SciPy odeint, tight tolerances), dense LU
(numpy) for the generated sparse LU, and the thesis' numbers.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from myoforge.runtime import Kernel, simulate
from myoforge.runtime.fibre import (Fibre, FibreParameters, simulate_fibre, tridiag_matvec,
                                    tridiagonal_matrices)
from myoforge.runtime.protocols import Constant, PulseTimes

FAST = "shorten_fast"
SLOW = "shorten_slow"


def _slope(hs, errs):
    return float(np.polyfit(np.log(hs), np.log(errs), 1)[0])


def _heat_fibre(dx, dt, theta, length=1.0):
    f = Fibre(FAST, FibreParameters(length=length, dx=dx), dt=dt, theta=theta, coupling="lagged")
    return f, f.params.sigma_i / (f.params.Am * f.Cm)  # diffusivity [mm^2/ms]


def _heat_run(f, t_end):
    V = np.cos(np.pi * f.x / f.params.length)
    zero = np.zeros(f.n)
    for _ in range(int(round(t_end / f.dt))):
        V = f.diffusion_step(V, zero)
    return V


def test_diffusion_converges_in_space_to_the_heat_equation():
    """V_t = D V_xx, V = cos(pi x/L) e^{-D pi^2 t/L^2}: second order in h (Crank-Nicolson, tiny dt)."""
    hs, errs = [0.1, 0.05, 0.025, 0.0125], []
    for h in hs:
        f, D = _heat_fibre(h, 1e-4, 0.5)
        t_end = 0.02
        exact = np.cos(np.pi * f.x) * np.exp(-D * np.pi**2 * t_end)
        errs.append(np.max(np.abs(_heat_run(f, t_end) - exact)))
    assert 1.8 < _slope(hs, errs) < 2.2, errs


@pytest.mark.parametrize("theta, order", [(1.0, 1.0), (0.5, 2.0)])
def test_diffusion_converges_in_time(theta, order):
    """Against expm of the semi-discrete system M V' = -K V: order 1 (implicit Euler) and 2 (Crank-Nicolson)."""
    dts, errs = [0.004, 0.002, 0.001, 0.0005], []
    for dt in dts:
        f, _ = _heat_fibre(0.05, dt, theta)
        (md, me), (kd, ke) = f.M, f.K
        M = np.diag(md) + np.diag(me, 1) + np.diag(me, -1)
        K = np.diag(kd) + np.diag(ke, 1) + np.diag(ke, -1)
        t_end = 0.04
        ref = expm(-np.linalg.solve(M, K) * t_end) @ np.cos(np.pi * f.x)
        errs.append(np.max(np.abs(_heat_run(f, t_end) - ref)))
    assert abs(_slope(dts, errs) - order) < 0.15, errs


def test_banded_and_lapack_solvers_agree():
    f1 = Fibre(FAST, FibreParameters(length=2.0, dx=0.05), solver="lapack")
    f2 = Fibre(FAST, FibreParameters(length=2.0, dx=0.05), solver="banded")
    rng = np.random.default_rng(1)
    V, phi = rng.standard_normal(f1.n), rng.standard_normal(f1.n)
    assert np.allclose(f1.diffusion_step(V, phi), f2.diffusion_step(V, phi), rtol=1e-12, atol=1e-12)
    assert np.allclose(f1.extracellular_solve(V), f2.extracellular_solve(V), rtol=1e-10, atol=1e-12)


def test_extracellular_solve_manufactured_solution():
    """(s_i+s_e) phi'' = -s_i V'' + i_e (thesis 3.19) with V = cos(pi x/L), phi = cos(2 pi x/L): second order in h."""
    L = 4.0
    hs, errs = [0.2, 0.1, 0.05, 0.025], []
    for h in hs:
        f = Fibre(FAST, FibreParameters(length=L, dx=h))
        si, se = f.params.sigma_i, f.params.sigma_e
        x = f.x
        V = np.cos(np.pi * x / L)
        phi_exact = np.cos(2 * np.pi * x / L)  # zero mean on [0, L]
        i_e = -(si + se) * (2 * np.pi / L) ** 2 * phi_exact - si * (np.pi / L) ** 2 * V
        errs.append(np.max(np.abs(f.extracellular_solve(V, i_e) - phi_exact)))
    assert 1.8 < _slope(hs, errs) < 2.2, errs
    assert errs[-1] < 1e-3


def test_extracellular_potential_is_the_1d_bidomain_relation():
    """No extracellular stimulus, sealed ends: phi_e = -s_i/(s_i+s_e) (V - mean V), exactly (the FE matrices are proportional)."""
    f = Fibre(FAST, FibreParameters(length=3.0, dx=0.1))
    V = np.tanh(4 * (f.x - 1.2)) * 50 - 30
    phi = f.extracellular_solve(V)
    si, se = f.params.sigma_i, f.params.sigma_e
    w = tridiag_matvec(*f.M0, np.ones(f.n))
    expect = -si / (si + se) * (V - np.dot(w, V) / w.sum())
    assert np.allclose(phi, expect, atol=1e-10)


def test_mass_and_stiffness_matrices():
    """Row sums: the mass matrix integrates 1 to the length, the stiffness annihilates constants and
    gives int s (x^2)'' phi = -2 s h for interior nodes of x^2."""
    d, e = tridiagonal_matrices(11, 0.1, 3.0, "mass")
    assert np.isclose(d.sum() + 2 * e.sum(), 3.0 * 1.0)
    kd, ke = tridiagonal_matrices(11, 0.1, 2.0, "stiffness")
    x = np.linspace(0, 1, 11)
    assert np.allclose(tridiag_matvec(kd, ke, np.ones(11)), 0.0)
    assert np.allclose(tridiag_matvec(kd, ke, x**2)[1:-1], -2 * 2.0 * 0.1)


# -- the batched implicit reaction step ---------------------------------------

@pytest.fixture(scope="module")
def ap_states():
    """States of one fast cell along an AP (every 0.1 ms over 8 ms), with the stimulus each saw."""
    k = Kernel(FAST)
    stim = PulseTimes(times=(0.5,), amplitude=150.0, width=0.5)
    r = simulate(k, 8.0, dt_out=0.1, inputs={"wal_environment/I_HH": stim}, rtol=1e-10, atol=1e-12)
    return k, np.ascontiguousarray(r.states.T), r.t, stim.values(r.t)


def test_generated_sparse_lu_solves_the_newton_system(ap_states):
    """lu_factor_batch/lu_solve_batch against numpy's dense solve of (I - gamma J) x = b."""
    k, Y, t, u = ap_states
    mod = k.module
    n = Y.shape[1]
    P = np.ascontiguousarray(np.repeat(k.parameters()[:, None], n, 1))
    U = np.ascontiguousarray(u[None, :])
    jv = mod.jacobian_batch(0.0, Y, P, U)
    gamma = np.geomspace(1e-4, 1.0, n)
    lu = mod.lu_factor_batch(gamma, jv)
    b = np.random.default_rng(0).standard_normal(Y.shape)
    x = b.copy()
    mod.lu_solve_batch(lu, x)
    for c in range(0, n, 7):
        A = np.eye(k.n_states) - gamma[c] * k.jacobian_sparse(jv[:, c]).toarray()
        ref = np.linalg.solve(A, b[:, c])
        assert np.max(np.abs(x[:, c] - ref)) <= 1e-9 * np.max(np.abs(ref))
    assert mod.LU_NNZ >= mod.JAC_NNZ and sorted(mod.LU_ORDER) == list(range(k.n_states))
    # one cell at a time (CVODE's Newton matrix; the tables' scalar path): the same bits as in the batch
    for c in (0, 40, n - 1):
        lu1 = mod.lu_factor_batch(gamma[c:c + 1], np.ascontiguousarray(jv[:, c:c + 1]))
        assert np.array_equal(lu1[:, 0], lu[:, c])
        x1 = np.ascontiguousarray(b[:, c:c + 1])
        mod.lu_solve_batch(lu1, x1)
        assert np.array_equal(x1[:, 0], x[:, c])


@pytest.mark.parametrize("method, order", [("backward_euler", 1), ("sdirk2", 2)])
def test_batch_step_against_lsoda_per_node(ap_states, method, order):
    """One step from every state along the AP against SciPy LSODA at rtol 1e-10; errors shrink at the method's order."""
    from scipy.integrate import odeint

    from myoforge.runtime._batch import BatchStepper

    k, Y, t, u = ap_states
    mod = k.module
    n = Y.shape[1]
    P = np.ascontiguousarray(np.repeat(k.parameters()[:, None], n, 1))
    U = np.ascontiguousarray(u[None, :])
    iv = k.state_index("wal_environment/vS")
    p = k.parameters()
    scale = np.maximum(np.abs(k.initial_state()), 1e-4)
    errs = []
    hs = (0.01, 0.005)
    for h in hs:
        ref = np.empty(n)
        for c in range(n):
            uc = np.array([u[c]])
            sol = odeint(lambda yy, tt: mod.rhs(tt, yy, p, uc), Y[:, c], [0.0, h],
                         Dfun=lambda yy, tt: mod.jacobian(tt, yy, p, uc), rtol=1e-11, atol=1e-13, mxstep=100000)
            ref[c] = sol[-1, iv]
        s = BatchStepper(mod, method, rtol=1e-7, atol=1e-7 * scale, max_newton=10, max_halvings=0)
        Z = Y.copy()
        assert s.advance(0.0, h, Z, P, U) is None
        errs.append(np.max(np.abs(Z[iv] - ref)))
    # local error O(h^{order+1})
    observed = np.log(errs[0] / errs[1]) / np.log(2)
    assert observed > order + 0.6, errs
    if method == "sdirk2":
        assert errs[0] < 0.05  # mV, over the whole AP including the upstroke


def test_fibre_cv_with_the_batch_step_matches_per_node_lsoda():
    """Same fibre, same splitting and dt = 0.01 ms: the SDIRK2 batch reaction vs per-node LSODA (rtol 1e-8): CV within 0.5 %."""
    opts = dict(length=6.0, dx=0.25, dt=0.01, dt_record=0.5)
    a = simulate_fibre(FAST, 4.0, reaction="sdirk2", **opts)
    b = simulate_fibre(FAST, 4.0, reaction="lsoda", **opts)
    cv_a, cv_b = a.conduction_velocity(), b.conduction_velocity()
    assert abs(cv_a - cv_b) / cv_b < 0.005, (cv_a, cv_b)
    assert np.max(np.abs(a.activation_time - b.activation_time)) < 0.01  # ms


def test_segments_advance_as_separate_calls_and_keep_their_jacobians(ap_states):
    """advance_segments on the full arrays: each segment's cells end where a stepper of their own, called on
    them alone with the same t0 and h, puts them (to the bit: the same blocks, the same operations); a segment
    with h = 0 is left alone; steps of one length reuse the Jacobian; bad segments raise."""
    from myoforge.runtime._batch import BatchStepper

    k, Y, t, u = ap_states
    mod = k.module
    Y = np.ascontiguousarray(Y[:, :64])
    n = Y.shape[1]
    P = np.ascontiguousarray(np.repeat(k.parameters()[:, None], n, 1))
    U = np.ascontiguousarray(u[None, :n])
    atol = 1e-6 * np.maximum(np.abs(k.initial_state()), 1e-6)
    start, end = np.array([0, 16, 48], np.intc), np.array([16, 48, 64], np.intc)
    t0, h = np.array([0.0, 0.1, 0.2]), np.array([0.01, 0.04, 0.0])
    whole = BatchStepper(mod, "sdirk2", block=16, rtol=1e-6, atol=atol)
    Z = Y.copy()
    for _ in range(3):
        assert whole.advance_segments(start, end, t0, h, Z, P, U) is None
    for a, b, t_a, h_a in zip(start, end, t0, h):
        own = BatchStepper(mod, "sdirk2", block=16, rtol=1e-6, atol=atol)
        part = np.ascontiguousarray(Y[:, a:b])
        for _ in range(3):
            if h_a > 0:
                assert own.advance(t_a, h_a, part, np.ascontiguousarray(P[:, a:b]), np.ascontiguousarray(U[:, a:b])) is None
        assert np.array_equal(Z[:, a:b], part)
    assert np.array_equal(Z[:, 48:], Y[:, 48:]) and not np.array_equal(Z[:, :48], Y[:, :48])
    # three equal steps of each segment: one Jacobian per block of 16 cells (max_jac_age 5), not one per step
    assert whole.stats["jacobian_cells"] == 48 and whole.stats["steps"] == 9
    for bad in ([8], [70]):
        with pytest.raises(ValueError, match="segment 0"):
            whole.advance_segments(np.array(bad, np.intc), np.array([64], np.intc), t0[:1], h[:1], Z, P, U)
    with pytest.raises(ValueError, match="one entry per segment"):
        whole.advance_segments(start, end[:2], t0, h, Z, P, U)
    # count: the first segments of longer arrays, as the same call on those alone
    first, firsts = Y.copy(), Y.copy()
    again = [BatchStepper(mod, "sdirk2", block=16, rtol=1e-6, atol=atol) for _ in range(2)]
    assert again[0].advance_segments(start, end, t0, h, first, P, U, 1, 2) is None
    assert again[1].advance_segments(start[:2], end[:2], t0[:2], h[:2], firsts, P, U) is None
    assert np.array_equal(first, firsts) and not np.array_equal(first[:, :48], Y[:, :48])
    assert np.array_equal(first[:, 48:], Y[:, 48:]) and again[0].stats == again[1].stats
    with pytest.raises(ValueError, match="count 4"):
        whole.advance_segments(start, end, t0, h, Z, P, U, 1, 4)
    with pytest.raises(ValueError, match="implicit"):
        BatchStepper(mod, "heun").advance_segments(start, end, t0, h, Z, P, U)


def test_heun_reference_path_agrees_with_the_implicit_step():
    """The explicit reference (Heun at dt/40) and SDIRK2 give the same fibre CV at the same splitting."""
    opts = dict(length=4.0, dx=0.25, dt=0.01, dt_record=0.5)
    a = simulate_fibre(FAST, 3.0, reaction="sdirk2", **opts)
    b = simulate_fibre(FAST, 3.0, reaction="heun", reaction_substeps=40, **opts)
    assert abs(a.conduction_velocity() - b.conduction_velocity()) / b.conduction_velocity() < 0.005


# -- the whole fibre ------------------------------------------------------------

@pytest.fixture(scope="module")
def fast_fibre():
    return simulate_fibre(FAST, 12.0, length=20.0, dx=0.25, stimulus="end", dt_record=0.1, probes=[40])


def test_ap_propagates_from_the_stimulated_end(fast_fibre):
    r = fast_fibre
    act = r.activation_time
    assert np.all(np.isfinite(act[r.x > 1.0]))
    assert np.all(np.diff(act[r.x > 1.0]) > 0)  # later with distance
    # thesis Fig. 4.3: peak about 35 mV (the single cell peaks at 34.9 mV)
    assert 28.0 < r.propagated_peak() < 40.0
    # the recorded probe trace and the 0.1 ms record agree at the probe node
    tp, vp = r.probes[40]
    assert np.allclose(np.interp(r.t, tp, vp), r.V[:, 40], atol=1e-9)


def test_conduction_velocity_at_a_moderate_grid(fast_fibre):
    """CV at 0.25 mm: between 1.5 and 2.5 m/s (thesis: 2.033 m/s converged at 0.0625 mm, higher at coarser grids;
    our values and why they are lower are in docs/fibre_cv_study.md)."""
    cv = fast_fibre.conduction_velocity()
    assert 1.5 < cv < 2.5, cv
    # the two CV definitions agree to a few per cent far from the stimulus
    assert abs(fast_fibre.conduction_velocity_thesis(15.0) - cv) / cv < 0.05


def test_murf_record_and_save(tmp_path):
    from myoforge.runtime.fibre import MURF, run_murfs

    murfs = [MURF(FAST, (0.0, 20.0), 30.0, dict(length=4.0, dx=0.25)),
             MURF("shorten_slow", (0.0,), 30.0, dict(length=4.0, dx=0.25))]
    results = run_murfs(murfs, processes=2, progress=False)
    for r in results:
        a2 = r.murf["razumova/A_2"]
        assert a2.shape == (31, r.x.size) and np.allclose(np.diff(r.t_murf), 1.0)
        assert a2.max() > 3 * a2[0].max()  # crossbridges cycle after the AP (rest: 0.23 slow)
        assert r.stimulus_node == (r.x.size - 1) // 2
    fast = results[0].murf["razumova/A_2"][:, results[0].stimulus_node]
    assert fast[25] > fast[19]  # the second firing at 20 ms raises A_2 again
    path = tmp_path / "murf.npz"
    results[0].save(path)
    d = np.load(path)
    assert np.array_equal(d["murf:razumova/A_2"], results[0].murf["razumova/A_2"])


def test_cli_simulate_fibre(tmp_path, capsys):
    from myoforge.cli import main

    out = tmp_path / "f.npz"
    rc = main(["simulate-fibre", "--length", "4", "--dx", "0.25", "--duration", "3", "--save", str(out),
               "--plot", str(tmp_path / "f.png")])
    text = capsys.readouterr().out
    assert rc == 0 and "conduction velocity" in text and out.exists() and (tmp_path / "f.png").exists()
    assert main(["simulate-fibre", "--dx", "0.3", "--duration", "1"]) == 2
    assert "does not divide" in capsys.readouterr().err
    # the default gives the pulse to the diffusion step; the thesis' split and adaptive steps reach the run
    # (its saved settings say what ran)
    import json

    settings = json.loads(str(np.load(out)["meta"]))["settings"]
    assert settings["stimulus_step"] == "diffusion" and not settings["adaptive"]
    assert main(["simulate-fibre", "--length", "4", "--dx", "0.25", "--duration", "3", "--stimulus-step", "reaction",
                 "--adaptive", "--save", str(out)]) == 0
    assert "the pulse in the reaction step, adaptive steps" in capsys.readouterr().out
    settings = json.loads(str(np.load(out)["meta"]))["settings"]
    assert settings["stimulus_step"] == "reaction" and settings["adaptive"] and settings["dv_max"] == 0.5


def test_bad_fibre_settings_are_clear():
    with pytest.raises(ValueError, match="splitting"):
        Fibre(FAST, splitting="lie")
    with pytest.raises(ValueError, match="divide"):
        Fibre(FAST, dt=0.01).run(0.015)
    with pytest.raises(KeyError, match="no state named"):
        from myoforge.runtime.fibre import CellRoles

        Fibre(FAST, roles=CellRoles("x/V", "wal_environment/I_HH", None))


def _apply_plan(plan, A, b):
    """Run the LU plan in Python (the same eliminations the C printer emits) on a dense matrix A."""
    idx = plan.slot_map()
    a = np.zeros(plan.nnz)
    for (r, c), s in idx.items():
        a[s] = A[r, c]
    for piv, below, right in plan.steps():
        d = idx[(piv, piv)]
        a[d] = 1.0 / a[d]
        for r in below:
            a[idx[(r, piv)]] *= a[d]
            for c in right:
                a[idx[(r, c)]] -= a[idx[(r, piv)]] * a[idx[(piv, c)]]
    x = b.copy()
    for piv, below, _ in plan.steps():
        for r in below:
            x[r] -= a[idx[(r, piv)]] * x[piv]
    for piv, _, right in reversed(plan.steps()):
        x[piv] = (x[piv] - sum(a[idx[(piv, c)]] * x[c] for c in right)) * a[idx[(piv, piv)]]
    return x


def test_sparse_lu_plan_on_random_patterns():
    """The static plan (ordering, fill, elimination list) solves random sparse systems like a dense solver."""
    from myoforge.codegen.passes.sparse_lu import plan_lu, symbolic_fill

    rng = np.random.default_rng(7)
    for trial in range(40):
        n = int(rng.integers(1, 30))
        mask = rng.random((n, n)) < rng.uniform(0.02, 0.3)
        rows, cols = np.nonzero(mask)
        plan = plan_lu(n, list(rows), list(cols))
        A = np.where(mask, rng.standard_normal((n, n)), 0.0) + np.eye(n) * (n + 2.0)  # diagonally dominant
        b = rng.standard_normal(n)
        assert np.allclose(_apply_plan(plan, A, b), np.linalg.solve(A, b), rtol=1e-10, atol=1e-12)
        pattern = set(zip(rows, cols)) | {(i, i) for i in range(n)}
        assert set(plan.slots) >= pattern
        assert len(plan.slots) <= len(symbolic_fill(n, pattern, list(range(n))))  # never worse than no reordering


def test_any_kernel_with_a_voltage_and_a_stimulus(fresh_cache):
    """A fibre of another compiled model: its unit names are checked (clear error), or taken as given."""
    from conftest import compiled

    from myoforge.runtime.fibre import CellRoles

    small = Kernel(compiled(Path(__file__).parent / "models" / "hh_small.cellml", inputs=["membrane/i_stim"]))
    roles = CellRoles("membrane/V", "membrane/i_stim", None)
    with pytest.raises(ValueError, match=r"membrane/i_stim is in 'mV_per_ms'"):
        Fibre(small, FibreParameters(length=2.0, dx=0.1), roles=roles)
    f = Fibre(small, FibreParameters(length=2.0, dx=0.1, stimulus_current=50.0), roles=roles, check_units=False)
    r = f.run(1.0, dt_record=0.1)
    assert np.all(np.isfinite(r.V))
    # at the end of the 0.1 ms pulse the stimulated end is depolarised, and the depolarisation spreads
    assert r.V[1, 0] > r.V[1, -1] + 1.0
    assert r.V[1, 2] > r.V[0, 2] + 0.1


# -- tests that catch one-line mutations (hardening issue, item 10) ------------------------------------

def test_three_node_matrices_against_hand_assembly():
    """Linear elements, 3 nodes, spacing h, coefficient c: M = c h/6 [[2,1,0],[1,4,1],[0,1,2]] and
    K = c/h [[1,-1,0],[-1,2,-1],[0,-1,1]], assembled by hand (a mass matrix with the right row sums but
    wrong entries changed the CV by 2.2 % and passed the row-sum test)."""
    h, c = 0.3, 1.7
    d, e = tridiagonal_matrices(3, h, c, "mass")
    assert np.allclose(d, c * h / 6 * np.array([2.0, 4.0, 2.0])) and np.allclose(e, c * h / 6 * np.array([1.0, 1.0]))
    d, e = tridiagonal_matrices(3, h, c, "mass", lumped=True)
    assert np.allclose(d, c * h * np.array([0.5, 1.0, 0.5])) and np.allclose(e, 0.0)
    d, e = tridiagonal_matrices(3, h, c, "stiffness")
    assert np.allclose(d, c / h * np.array([1.0, 2.0, 1.0])) and np.allclose(e, -c / h * np.array([1.0, 1.0]))


@pytest.mark.parametrize("splitting, theta, coupling, cv", [
    ("godunov", 1.0, "lagged", 1.8416),      # docs/fibre_cv_study.md, dx 0.0625 mm, dt 0.01 ms
    ("strang", 0.5, "implicit", 1.9146),
])
def test_converged_conduction_velocities_are_pinned_to_their_documented_digits(splitting, theta, coupling, cv):
    """The CVs of docs/fibre_cv_study.md at dx = 0.0625 mm within 0.3 %: a 1 % change (a conductivity,
    the implicit coupling's effective sigma, the stimulus) fails.  The band is wider than the study's
    4 digits only by the round-off of a different machine's libm."""
    r = simulate_fibre("shorten_fast", 24.0, dx=0.0625, dt=0.01, splitting=splitting, theta=theta,
                       coupling=coupling, dt_record=0.5)
    assert r.conduction_velocity(8.0, 24.0) == pytest.approx(cv, rel=3e-3)


# -- multirate steps at rest (speed issue, item 1) ------------------------------------------------------

@pytest.mark.parametrize("lead", [0.05, 0.5])
def test_adaptive_steps_keep_the_murf_within_the_fixed_steps_accuracy(lead):
    """A centre-stimulated MURF (8 mm, two pulses 30 ms apart, 60 ms): with adaptive steps the A_1 and A_2
    of every node every 1 ms stay within 0.5 % of their range of the fixed-step run, the CV within 0.5 %,
    the recording grid is the same, and far fewer cell right-hand sides are evaluated.  Also with a lead
    longer than the pulse (0.1 ms), where the stimulated block once went back to long steps between
    ``lead`` before the pulse and the pulse, and its delayed reaction then integrated the stimulus from
    before the pulse (the stimulated node's A 11 % off on the 40 Hz MURF)."""
    p = FibreParameters(length=8.0, dx=0.0625, stimulus_node="centre")
    runs = {a: Fibre(FAST, p).run(60.0, firing_times=(0.5, 30.5), dt_record=1.0, adaptive=a, lead=lead)
            for a in (False, True)}
    fixed, ad = runs[False], runs[True]
    assert np.array_equal(fixed.t_murf, ad.t_murf) and np.array_equal(fixed.t, ad.t)
    for name, a in fixed.murf.items():
        assert np.max(np.abs(ad.murf[name] - a)) < 0.005 * (a.max() - a.min()), name
    assert ad.conduction_velocity() == pytest.approx(fixed.conduction_velocity(), rel=0.005)
    assert np.isfinite(ad.activation_time).all()
    # the stimulated node inside its block, not on an edge: activation times within 1e-3 ms of the fixed step's
    # (7.6e-3 ms with the node on the edge of a block that waits while its neighbour is stimulated)
    assert np.max(np.abs(ad.activation_time - fixed.activation_time)) < 1e-3
    assert ad.stats["reaction_rhs_cells"] < 0.5 * fixed.stats["reaction_rhs_cells"]
    assert ad.stats["long_steps"] > 0 and ad.stats["block_reactions_deferred"] > 0
    # step lengths are whole ticks, so equal steps keep the block's Jacobian (up to max_jac_age = 5 steps); with
    # lengths that differ by round-off, nearly every block step made a new one
    assert ad.stats["reaction_jacobian_cells"] < 0.4 * ad.stats["reaction_steps"] * 16
    with pytest.raises(ValueError, match="adaptive steps need Godunov"):
        Fibre(FAST, p, splitting="strang").run(2.0, adaptive=True)


def test_the_stimulated_blocks_short_steps_keep_its_node_on_the_fixed_step():
    """The pulse drives the stimulated node far above the others (65 mV against 32), and its slow states then
    relax in ways the dV/dt bound does not see: with that block's steps as long as the resting blocks' (0.5 ms)
    between pulses, its A drifted from the fixed step's pulse by pulse (0.41 % of their range on the 500 ms,
    40 Hz MURF, the largest difference on the fibre).  With at most ``dt_stimulated`` (0.05 ms) there, it stays
    on the fixed step's (4 pulses, 8 mm: 0.02 % against 0.19 %).  With the thesis' split of the pulse, which
    makes that overshoot; with the pulse in the diffusion step (the default) the long steps there cost 0.08 %."""
    p = FibreParameters(length=8.0, dx=0.0625, stimulus_node="centre")
    firing = (0.5, 25.5, 50.5, 75.5)
    fixed = Fibre(FAST, p, stimulus_step="reaction").run(100.0, firing_times=firing, dt_record=1.0)
    s = fixed.stimulus_node

    def error_at_the_stimulated_node(**kw):
        ad = Fibre(FAST, p, stimulus_step="reaction").run(100.0, firing_times=firing, dt_record=1.0, adaptive=True,
                                                          **kw)
        assert ad.settings["dt_stimulated"] == pytest.approx(kw.get("dt_stimulated", 0.05))
        return max(np.max(np.abs(ad.murf[n][:, s] - a[:, s])) / np.ptp(a) for n, a in fixed.murf.items())

    assert error_at_the_stimulated_node() < 0.0006
    assert error_at_the_stimulated_node(dt_stimulated=0.5) > 0.0015  # what the short steps there remove


# -- the pulse in the diffusion step (stimulus_step="diffusion") ------------------------------------------------

@pytest.mark.parametrize("node, lumped", [("end", False), ("centre", False), (32, True)])
def test_the_pulse_in_the_diffusion_step_injects_the_pulses_charge(node, lumped):
    """With no-flux ends K has zero column sums, so a diffusion step changes the membrane charge
    1^T M V = int Am Cm V dx only by its source: dt i_s int phi_s dx per step (i_s [uA/mm^3] over the
    stimulated node's hat function: h, or h/2 at an end), whatever the node, the mass matrix or the step
    length.  It is also the charge the reaction step injects, dt I_s/Cm at the node times the node's
    column of M.  The source in mV/ms is the cell model's own dV/dt per stimulus input (measured from its
    compiled RHS) times that input."""
    from myoforge.runtime.fibre import stimulus_gain

    p = FibreParameters(length=2.0, dx=0.0625, stimulus_node=node, stimulus_current=8000.0)
    f = Fibre(FAST, p, lumped_mass=lumped, stimulus_step="diffusion")
    rng = np.random.default_rng(3)
    V, phi = -80.0 + 10.0 * rng.random(f.n), rng.random(f.n)
    g = stimulus_gain(f.kernel, f.roles, f.cell_parameters) * f.roles.voltage_factor / f.roles.time_factor
    I_s = f._stim_scale * 100.0 * p.stimulus_current / p.Am  # the reaction's stimulus input (Fibre.run)
    source = g * I_s
    assert source == pytest.approx(p.stimulus_current / (p.Am * f.Cm), rel=1e-12) and source > 0
    md, me = f.M
    for multiple in (1, 5):
        dt = f.dt * multiple
        W = f.diffusion_step(V, phi, multiple=multiple, source=source)
        W0 = f.diffusion_step(V, phi, multiple=multiple)
        charge = np.sum(tridiag_matvec(md, me, W - W0))
        width = p.dx if 0 < f.stim_node < f.n - 1 else 0.5 * p.dx  # int phi_s dx: an end node's is half
        assert charge == pytest.approx(dt * p.stimulus_current * width, rel=1e-10)
        col = tridiag_matvec(md, me, np.eye(f.n)[f.stim_node])
        assert np.sum(col) * dt * source == pytest.approx(charge, rel=1e-10)  # what the reaction injects
    with pytest.raises(ValueError, match="stimulus_step must be one of"):
        Fibre(FAST, p, stimulus_step="membrane")


def test_the_pulse_in_the_diffusion_step_converges_at_the_stimulated_node():
    """The thesis' split gives the pulse to the reaction: the stimulated cell's channels see V driven up by
    dt I_s/Cm within the step (160 mV at dt = 0.01 ms) before the diffusion takes most of it away, and the
    node's peak V converges to the limit only as fast as dt shrinks.  With the pulse in the diffusion step
    the peak is near the limit already at dt = 0.01.  Both splittings converge to the same peak: the gap
    between them halves with dt (first order), and the fine runs of the two agree."""
    p = FibreParameters(length=4.0, dx=0.0625, stimulus_node="centre")
    peak = {(split, dt): Fibre(FAST, p, dt=dt, stimulus_step=split).run(4.0, dt_record=0.5).peak_V
            for split in ("reaction", "diffusion") for dt in (0.01, 0.005, 0.0025)}
    s = Fibre(FAST, p).stim_node
    # the default is the split that converges
    assert np.array_equal(Fibre(FAST, p).run(4.0, dt_record=0.5).peak_V, peak["diffusion", 0.01])
    d = {dt: peak["diffusion", dt][s] for dt in (0.01, 0.005, 0.0025)}
    r = {dt: peak["reaction", dt][s] for dt in (0.01, 0.005, 0.0025)}
    assert abs(d[0.01] - d[0.0025]) < 2.0 and abs(r[0.01] - r[0.0025]) > 8.0
    gap = {dt: d[dt] - r[dt] for dt in d}
    assert gap[0.01] > 0 and 1.6 < gap[0.01] / gap[0.005] < 2.4 and 1.6 < gap[0.005] / gap[0.0025] < 2.4
    # away from the stimulated node the two splittings differ by a small part of the dt error (0.05 mV against
    # 0.7 mV between dt = 0.01 and 0.0025)
    far = np.abs(np.arange(p.n_nodes()) - s) > 8
    split_gap = np.max(np.abs(peak["diffusion", 0.01][far] - peak["reaction", 0.01][far]))
    assert split_gap < 0.2 * np.max(np.abs(peak["reaction", 0.01][far] - peak["reaction", 0.0025][far]))


def test_the_slow_fibres_crossbridge_states_do_not_drift_from_the_fixed_step_pulse_by_pulse():
    """With reaction steps from V's rate alone (up to 0.5 ms between APs), the slow model's A_1 and A_2 at the
    fibre's ends fell behind the fixed step's a little more with every pulse (measured at rest, just before
    the next pulse; on the 32 mm, 500 ms MURF that made the error against a fine reference at the ends
    larger than Heun's).  With the steps also bounded by the A's own rates (``da_max``, the default) they
    stay on it: 8 mm, 10 Hz, after two pulses, 5.1e-5 of the range against 1.1e-4."""
    p = FibreParameters(length=8.0, dx=0.0625, stimulus_node="centre")
    firing = (0.5, 100.5)
    fixed = Fibre(SLOW, p, stimulus_step="diffusion").run(200.0, firing_times=firing, dt_record=1.0)

    def drift_at_the_ends(**kw):
        ad = Fibre(SLOW, p, stimulus_step="diffusion").run(200.0, firing_times=firing, dt_record=1.0, adaptive=True,
                                                           **kw)
        assert ad.settings["da_max"] == kw.get("da_max", 0.003)
        return max(np.max(np.abs(ad.murf[n][-1, [0, -1]] - a[-1, [0, -1]])) / np.ptp(a) for n, a in fixed.murf.items())

    assert drift_at_the_ends() < 7e-5
    assert drift_at_the_ends(da_max=None) > 9e-5
    with pytest.raises(ValueError, match="da_max"):
        Fibre(SLOW, p).run(1.0, adaptive=True, da_max=-1.0)


def test_a_centre_stimulated_cv_is_the_end_stimulated_cv_over_the_same_distances():
    """The issue saw a centre-stimulated fibre report a CV 2.4 % below the end-stimulated one.  The default
    window is 1/4 to 3/4 of the way to the far end, so a centre stimulus measures half as far from the
    stimulus, where the wave (from cells not at rest) is still speeding up.  Over the same distances from
    the stimulus the two agree; the report names the window."""
    kw = dict(length=16.0, dx=0.125, dt=0.01, dt_record=0.5)
    end = simulate_fibre("shorten_fast", 14.0, stimulus="end", **kw)
    centre = simulate_fibre("shorten_fast", 10.0, stimulus="centre", **kw)
    (a, b), s = centre.cv_window(), centre.x[centre.stimulus_node]
    assert (a - s, b - s) == pytest.approx((2.0, 6.0)) and end.cv_window() == pytest.approx((4.0, 12.0))
    same = end.conduction_velocity(a - s, b - s)
    assert centre.conduction_velocity() == pytest.approx(same, rel=2e-3)
    assert end.conduction_velocity() > 1.01 * same  # farther from the stimulus: faster


# -- the compiled step between reactions (speed issue, item 1) --------------------------------------------------

@pytest.mark.parametrize("opts, adaptive", [
    (dict(), False),
    (dict(), True),
    (dict(splitting="strang", theta=0.5, coupling="implicit"), False),
    (dict(lumped_mass=True), False),
    (dict(stimulus_step="reaction"), False),
    (dict(stimulus_step="reaction"), True),
    (dict(stimulus_step="reaction", splitting="strang", theta=0.5, coupling="implicit"), False),
    (dict(stimulus_step="reaction", lumped_mass=True), False),
])
def test_the_compiled_diffusion_and_bookkeeping_give_the_numpy_results_to_the_bit(opts, adaptive):
    """FibreLinearAlgebra.diffuse and track_activation do the NumPy code's operations in its order: V, phi_e,
    the A states, the activation times and the peaks of a run are the same to the bit with and without them
    (Godunov and the adaptive run, Strang with Crank-Nicolson and the implicit coupling, a lumped mass; each
    with the pulse in the reaction and in the diffusion step)."""
    p = FibreParameters(length=6.0, dx=0.125, stimulus_node="centre")
    runs = []
    for compiled in (True, False):
        f = Fibre(FAST, p, **opts)
        assert f._linalg is not None
        if not compiled:
            f._linalg = None
        runs.append(f.run(6.0, firing_times=(0.5, 4.0), dt_record=0.5, adaptive=adaptive, probes=(3,)))
    a, b = runs
    for name in ("V", "phi_e", "activation_time", "peak_V", "y_final"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    for name in a.murf:
        assert np.array_equal(a.murf[name], b.murf[name]), name
    assert np.isfinite(a.activation_time).all()
    for name in ("steps", "long_steps", "block_reactions", "block_reactions_deferred", "reaction_rhs_cells"):
        assert a.stats.get(name) == b.stats.get(name), name
    if adaptive:
        assert a.stats["long_steps"] > 0 and a.stats["block_reactions_deferred"] > 0


def test_the_compiled_step_reports_a_non_finite_v_and_checks_its_arrays():
    from myoforge.runtime._fibre_step import track_activation

    n = 5
    V = np.array([0.0, 1.0, np.nan, 2.0, np.inf])
    args = [np.zeros(n), 0.01, 3, np.full(n, -np.inf), np.full(n, -1, np.int64), np.zeros((3, n)), np.zeros(n),
            np.zeros(n, np.uint8), np.zeros(n, np.uint8), np.zeros(n), -20.0]
    assert track_activation(V, *args) == 2
    assert np.array_equal(args[0], np.zeros(n))  # nothing updated
    with pytest.raises(ValueError, match="5 nodes"):
        track_activation(V, np.zeros(4), *args[1:])
    f = Fibre(FAST, FibreParameters(length=1.0, dx=0.25))
    with pytest.raises(ValueError, match="5 nodes"):
        f._linalg.diffuse(np.zeros(4), 1.0, np.zeros(5), np.ones(5), np.zeros(4), 1.0, 0.01, True, np.zeros(5))
    with pytest.raises(ValueError, match="source node 5"):
        f._linalg.diffuse(np.zeros(5), 1.0, np.zeros(5), np.ones(5), np.zeros(4), 1.0, 0.01, True, np.zeros(5),
                          5, 1.0)


def test_the_compiled_block_schedule_makes_the_numpy_decisions():
    """block_caps, grow_level and schedule_blocks (the adaptive run's per-tick schedule in C) against the NumPy
    expressions they replace, on random rates, levels, waits and ticks (edge cases: zero rates, waits beyond
    the cap, ticks that no level divides)."""
    from myoforge.runtime._fibre_step import BlockSchedule, block_caps, grow_level, schedule_blocks
    from myoforge.runtime.fibre import block_caps_reference, due_blocks, grow_step, next_levels

    rng = np.random.default_rng(7)
    levels = np.array([1, 2, 4, 5, 10, 20, 25, 50], np.int64)

    n, dt, dv_max = 200, 0.01, 0.25
    starts = np.array([0, 16, 48, 80, 112, 144, 176], np.int64)
    ends = np.append(starts[1:], n).astype(np.intc)
    nb = len(starts)
    stim, stim_level = 3, 5
    for trial in range(300):
        rate = rng.standard_normal(n) * 10.0 ** rng.uniform(-3, 3)
        rate[rng.random(n) < 0.2] = 0.0
        if trial % 7 == 0:
            rate[:] = 0.0
        cap = np.zeros(nb, np.int64)
        least = block_caps(rate, starts, levels, dv_max, dt, cap)
        want = block_caps_reference(rate, starts, levels, dv_max, dt)
        assert np.array_equal(cap, want) and least == want.min()
        end = int(rng.integers(1, 5000))
        m_now = int(rng.choice(levels))
        assert grow_level(m_now, end, levels) == grow_step(m_now, end, levels)
        level = rng.choice(levels, nb).astype(np.int64)
        pend = end - rng.integers(0, 80, nb)
        flush = bool(trial % 11 == 0)
        out = [np.full(nb, -1, np.intc), np.full(nb, -1, np.intc), np.full(nb, np.nan), np.full(nb, np.nan),
               np.full(nb, -1, np.int64)]
        level_c = level.copy()
        level_before = level.copy()
        n_due, m = schedule_blocks(end, flush, level_c, pend, cap, levels, starts.astype(np.intc), ends, 0.01,
                                   *out)
        due = due_blocks(end, flush, level, pend, cap)
        go = due[pend[due] < end]
        assert n_due == len(due) and m == len(go)
        assert np.array_equal(out[4][:m], go) and np.array_equal(out[0][:m], starts[go])
        assert np.array_equal(out[1][:m], ends[go])
        assert np.array_equal(out[2][:m], pend[go] * 0.01) and np.array_equal(out[3][:m], (end - pend[go]) * 0.01)
        level[due] = next_levels(level[due], cap[due], end, levels)
        assert np.array_equal(level_c, level)
        # BlockSchedule: the same with its arrays bound once, the written blocks' pending starts moved to end
        pend_b, cap_b = pend.copy(), cap.copy()
        sched = BlockSchedule(level_before, pend_b, cap_b, levels, starts.astype(np.intc), ends, n, 0.01, dv_max, dt,
                              stim, stim_level)
        m_b = sched.plan(end, flush)
        assert m_b == m and np.array_equal(level_before, level)
        assert np.array_equal(sched.s_out[:m], starts[go]) and np.array_equal(sched.h_out[:m], out[3][:m])
        want_pend = pend.copy()
        want_pend[go] = end
        assert np.array_equal(pend_b, want_pend)
        assert sched.done == m and sched.deferred == nb - n_due
        # caps: V's bound (the diffusion's next step from it), then V's and the recorded states' together, the
        # stimulated block's at most stim_level
        a_term = np.abs(rng.standard_normal(n)) * 10.0 ** rng.uniform(-3, 3)
        for extra in (None, a_term):
            mult = sched.caps(rate, extra, m_now, end)
            want_cap = block_caps_reference(rate if extra is None else np.maximum(np.abs(rate), extra), starts,
                                            levels, dv_max, dt)
            want_cap[stim] = min(want_cap[stim], stim_level)
            grown = grow_step(m_now, end, levels) if block_caps_reference(rate, starts, levels, dv_max, dt).min() \
                >= levels[-1] else 1
            assert np.array_equal(cap_b, want_cap) and mult == min(grown, stim_level)
    with pytest.raises(ValueError, match="one entry per block"):
        block_caps(np.zeros(n), starts, levels, dv_max, dt, np.zeros(3, np.int64))
    with pytest.raises(ValueError, match="block 0 starts at 0"):
        block_caps(np.zeros(n), np.array([0, 0], np.int64), levels, dv_max, dt, np.zeros(2, np.int64))
