"""Remove removable singularities of the Hodgkin-Huxley / GHK type.

Rewrites ``L(x) / (c*(exp(z) - 1))`` with ``z = a*x + b`` and ``L`` linear in
``x`` with the same root ``x0 = -b/a`` (so the quotient is 0/0 there) into
``(L/z)/c * ZOverExpm1(z)``.  The two are equal wherever the original is
defined, and ``ZOverExpm1`` is finite, continuous and smooth at ``z = 0``
(where it is 1).  Examples: Shorten's ``alpha_n = a*(V - V_n)/(1 -
exp(-(V - V_n)/K))`` at ``V = V_n`` and the GHK flux ``V*(c_i -
c_o*exp(-kV))/(1 - exp(-kV))`` at ``V = 0``.

The match is algebra (sympy ``expand``); where the model's numbers are
decimal floats the roots are compared to rounding (1e-12 relative), so a
quotient that is not 0/0 at the root is left alone.  The numerator ``L`` is
replaced by ``(dL/dx / a) * z``, which equals it up to that rounding.
"""
from __future__ import annotations

import sympy as sp

from ..functions import ZOverExpm1


def _is_zero(value, scale) -> bool:
    """Exactly zero, or (numbers from the model file) zero to rounding relative to ``scale``."""
    if value == 0:
        return True
    if value.is_number and scale.is_number:
        return abs(float(value)) <= 1e-12 * float(scale)
    return False


def _dynamic(expr, parameters):
    return {s for s in expr.free_symbols if s not in parameters}


def _exp_denominator(d):
    """Match ``c1*exp(z) + c0`` with ``c0 == -c1``; return (c1, z) or None."""
    if not d.is_Add or len(d.args) != 2:
        return None
    for term, other in ((d.args[0], d.args[1]), (d.args[1], d.args[0])):
        factors = sp.Mul.make_args(term)
        exps = [f for f in factors if isinstance(f, sp.exp)]
        if len(exps) != 1:
            continue
        c1 = sp.Mul(*[f for f in factors if f is not exps[0]])
        if c1.has(sp.exp) or other.has(sp.exp):
            continue
        if _is_zero(sp.expand(c1 + other), abs(c1)):
            return c1, exps[0].args[0]
    return None


def _fix_mul(m, parameters):
    factors = list(m.args)
    for k, f in enumerate(factors):
        if not (f.is_Pow and f.exp == -1):
            continue
        match = _exp_denominator(f.base)
        if match is None:
            continue
        c1, z = match
        dyn = _dynamic(z, parameters)
        if len(dyn) != 1:
            continue
        (x,) = dyn
        a = sp.diff(z, x)
        if a.has(x) or a == 0:
            continue
        x0 = sp.expand(x - z / a)
        if x0.has(x):
            continue
        for j, g in enumerate(factors):
            if j == k or not g.has(x):
                continue
            if sp.diff(g, x, 2) != 0:
                continue
            alpha = sp.diff(g, x)
            if not _is_zero(sp.expand(g.subs(x, x0)), abs(alpha * x0) + abs(g.subs(x, 0))):
                continue
            ratio = alpha / a  # g == ratio * z up to rounding of the model's own numbers
            rest = [h for i, h in enumerate(factors) if i not in (j, k)]
            return sp.Mul(*rest) * ratio / c1 * ZOverExpm1(z)
    return m


def _rewrite(expr, parameters):
    if expr.is_Atom or not expr.args:
        return expr
    args = tuple(_rewrite(a, parameters) for a in expr.args)
    if args != expr.args:
        expr = expr.func(*args)
    if expr.is_Mul:
        expr = _fix_mul(expr, parameters)
    return expr


def fix_singularities(ir):
    params = {v.symbol for v in ir.parameters}
    assignments = tuple((s, _rewrite(e, params)) for s, e in ir.assignments)
    rates = tuple(_rewrite(e, params) for e in ir.rates)
    return ir.replace(assignments=assignments, rates=rates)
