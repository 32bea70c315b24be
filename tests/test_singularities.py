"""Removable HH/GHK singularities: kernels finite at the 0/0 points and continuous across them."""
import numpy as np
import pytest
import sympy as sp

from myoforge.codegen.functions import ZOverExpm1
from myoforge.codegen.passes.singularities import _rewrite


def _vary(module, name, values):
    i = module.STATE_NAMES.index(name)
    p = module.default_parameters()
    u = np.zeros(module.N_INPUTS)
    out = []
    for v in values:
        y = module.initial_state()
        y[i] = v
        out.append((module.rhs(0.0, y, p, u), module.jacobian_values(0.0, y, p, u)))
    return out


# Shorten: V_m = -46 (alpha_m), V_n = -40 (alpha_n) mV; GHK fluxes at 0 mV.  Both membranes.
@pytest.mark.parametrize("state", ["wal_environment/vS", "wal_environment/vT"])
@pytest.mark.parametrize("v0", [-46.0, -40.0, 0.0])
def test_finite_and_continuous(shorten_module, state, v0):
    eps = [0.0, 1e-9, -1e-9, 1e-6, -1e-6]
    res = _vary(shorten_module, state, [v0 + e for e in eps])
    for f, j in res:
        assert np.all(np.isfinite(f)) and np.all(np.isfinite(j))
    f0, j0 = res[0]
    for (f, j), e in zip(res[1:], eps[1:]):
        # a jump would show as a difference not shrinking with |e|
        assert np.max(np.abs(f - f0) / (np.abs(f0) + 1.0)) < 1e-3 * abs(e) * 1e6 + 1e-9
        assert np.max(np.abs(j - j0) / (np.abs(j0) + 1.0)) < 1e-3 * abs(e) * 1e6 + 1e-9


def test_rewrite_matches_original_away_from_root():
    v, k = sp.symbols("v k", real=True)
    expr = sp.Float("0.0131") * (v + 40) / (1 - sp.exp(-(v + 40) / 7))
    new = _rewrite(expr, set())
    assert new.has(ZOverExpm1)
    for val in (-80.0, -40.5, -39.0, 10.0):
        assert float(new.subs(v, val).evalf()) == pytest.approx(float(expr.subs(v, val)), rel=1e-12)
    assert float(new.subs(v, -40).evalf()) == pytest.approx(0.0131 * 7, rel=1e-12)  # the limit


def test_rewrite_leaves_non_removable_alone():
    v = sp.Symbol("v", real=True)
    expr = (v + 41) / (1 - sp.exp(-(v + 40) / 7))  # numerator does not vanish at the root
    assert not _rewrite(expr, set()).has(ZOverExpm1)


def test_jacobian_of_a_fractional_power_is_finite_where_the_function_is(tmp_path):
    """d/dy (a y)^2.5 is 2.5 a (a y)^1.5: 0 at y = 0.  sympy's own form, 2.5 (a y)^2.5 / y, is 0 * inf = NaN
    there, and a metabolic state starting at 0 then failed under CVODE (own-models issue)."""
    import numpy as np

    from myoforge.runtime import Kernel, simulate
    from conftest import compiled

    f = tmp_path / "power.cellml"
    f.write_text('''<?xml version="1.0"?>
<model xmlns="http://www.cellml.org/cellml/2.0#" name="power">
  <component name="main">
    <variable name="t" units="dimensionless"/>
    <variable name="y" units="dimensionless" initial_value="0"/>
    <variable name="a" units="dimensionless" initial_value="3"/>
    <math xmlns="http://www.w3.org/1998/Math/MathML" xmlns:cellml="http://www.cellml.org/cellml/2.0#">
      <apply><eq/><apply><diff/><bvar><ci>t</ci></bvar><ci>y</ci></apply>
        <apply><minus/><cn cellml:units="dimensionless">1</cn>
          <apply><power/><apply><times/><ci>a</ci><ci>y</ci></apply><cn cellml:units="dimensionless">2.5</cn></apply></apply></apply>
    </math>
  </component>
</model>''')
    m = compiled(f)
    assert np.all(np.isfinite(m.jacobian(0.0, np.array([0.0]))))
    for y in (0.0, 0.1, 0.7):
        h = 1e-7
        fd = (m.rhs(0.0, np.array([y + h]))[0] - m.rhs(0.0, np.array([max(y - h, 0.0)]))[0]) / (y + h - max(y - h, 0.0))
        assert m.jacobian(0.0, np.array([y]))[0] == pytest.approx(fd, rel=1e-5, abs=1e-6)
    from myoforge.runtime.cell import cvode_available

    backend = "cvode" if cvode_available() else "lsoda"
    r = simulate(Kernel(m), 2.0, backend=backend)  # CVODE failed at t = 0 with the NaN entry
    assert np.all(np.isfinite(r.states)) and r.stats["backend"] == backend
