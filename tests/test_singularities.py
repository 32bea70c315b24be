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
