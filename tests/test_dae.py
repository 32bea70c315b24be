"""DAE / NLA models: algebraic loops found by libcellml's analyser are solved in the kernel."""
import numpy as np
import pytest
import sympy as sp

from myoforge.runtime import Kernel, simulate
from conftest import compiled, devset_model

# The five algebraic loops of the enterocyte model, copied from its CellML equations (component main)
ENTEROCYTE_LOOPS = [
    "v_K_tot - (v_K_Kir + v_K_NKE)",
    "v_Na_SGLT1 - (-2*v_SGLT1)",
    "v_Na_tot - (v_Na_NKE + v_Na_SGLT1)",
    "v_SGLT1 - Scale_SGLT1*v_SGLT1_raw",
    "v_Kir - Scale_Kir*v_Kir_raw",
]


def test_enterocyte_dae_constraints_hold_along_the_trajectory():
    path = devset_model("enterocyte-homeostasis")
    exprs = [sp.sympify(e) for e in ENTEROCYTE_LOOPS]
    names = sorted({str(s) for e in exprs for s in e.free_symbols})
    k = Kernel(compiled(path, outputs=[f"main/{n}" for n in names]))
    # u_e falls by 0.12 per s; beyond ~50 s the model's own exp() terms overflow (libcellml's
    # generated Python raises OverflowError there too), so the constraints are checked on [0, 40] s
    r = simulate(k, 40.0, dt_out=0.05, rtol=1e-8, atol=1e-10)
    assert np.all(np.isfinite(r.outputs))
    values = {n: r[f"main/{n}"] for n in names}
    for e in exprs:
        f = sp.lambdify(sorted(e.free_symbols, key=str), e)
        res = f(*[values[str(s)] for s in sorted(e.free_symbols, key=str)])
        scale = max(np.max(np.abs(values[str(s)])) for s in e.free_symbols)
        assert np.max(np.abs(res)) <= 1e-8 * max(scale, 1.0), (str(e), np.max(np.abs(res)))


def test_enterocyte_matches_libcellml_with_a_root_finder():
    """Independent path: libcellml's generated Python with scipy.optimize.root as nla_solve, BDF 1e-10."""
    from scipy.integrate import solve_ivp
    from libcellml_reference import LibcellmlModel

    path = devset_model("enterocyte-homeostasis")
    ref = LibcellmlModel(path)
    k = Kernel(compiled(path))
    t = np.linspace(0.0, 1000.0, 101)
    sol = solve_ivp(ref.rates, (0.0, 1000.0), ref.y0, method="BDF", rtol=1e-10, atol=1e-12, t_eval=t)
    assert sol.status == 0
    r = simulate(k, t_end=1000.0, t_eval=t, rtol=1e-10, atol=1e-12)
    span = np.ptp(sol.y.T, axis=0)
    span[span == 0] = 1.0
    assert np.max(np.abs(r.states - sol.y.T) / span) < 1e-6


def test_nonlinear_scalar_loop_newton_and_implicit_jacobian(tmp_path):
    """x' = -z with z + z^3 = x (a nonlinear loop in z): the kernel's Newton root and the
    implicit-function Jacobian dz/dx = 1/(1 + 3 z^2) against closed forms."""
    f = tmp_path / "loop.cellml"
    f.write_text('''<?xml version="1.0"?>
<model xmlns="http://www.cellml.org/cellml/2.0#" name="loop">
  <component name="c">
    <variable name="t" units="dimensionless"/>
    <variable name="x" units="dimensionless" initial_value="2"/>
    <variable name="z" units="dimensionless" initial_value="0.5"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML" xmlns:cellml="http://www.cellml.org/cellml/2.0#">
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>x</ci></apply><apply><minus/><ci>z</ci></apply></apply>
      <apply><eq/><apply><plus/><ci>z</ci><apply><power/><ci>z</ci><cn cellml:units="dimensionless">3</cn></apply></apply><ci>x</ci></apply>
    </math>
  </component>
</model>''')
    m = compiled(f, outputs=["c/z"])
    for x in (2.0, 10.0, -3.0, 1e-3, 0.0):
        z = m.outputs(0.0, np.array([x]))[0]
        assert z + z**3 == pytest.approx(x, abs=1e-12 * max(1.0, abs(x)))
        assert m.rhs(0.0, np.array([x]))[0] == pytest.approx(-z, rel=1e-14, abs=1e-300)
        assert m.jacobian(0.0, np.array([x]))[0, 0] == pytest.approx(-1.0 / (1.0 + 3.0 * z * z), rel=1e-12)
    r = simulate(Kernel(m), 5.0, rtol=1e-10, atol=1e-12)
    z = r["c/z"]
    np.testing.assert_allclose(z + z**3, r["c/x"], rtol=0, atol=1e-9)
